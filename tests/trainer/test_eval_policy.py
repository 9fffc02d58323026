"""Evaluating a trained policy: the fast observation changes no episode."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import pytest

from lgrl_trainer import evaluate
from lgrl_trainer.cli import main
from lgrl_trainer.local_planner import LocalPlanner
from lgrl_trainer.policy_agent import PolicyAgent


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run_dir = tmp_path_factory.mktemp("eval") / "run"
    rc = main(["train", "--env", "MiniGrid-DoorKey-5x5-v0", "--method", "lgrl", "--frames", "512", "--num-envs", "8",
               "--rollout-len", "32", "--no-concurrent", "--no-tensorboard", "--run-dir", str(run_dir)])  # fmt: skip
    assert rc == 0
    return run_dir


@pytest.mark.parametrize("env_id", ["MiniGrid-DoorKey-5x5-v0", "MiniGrid-KeyCorridorS3R1-v0", "BabyAI-GoToObj-v0"])
def test_policy_eval_is_the_same_with_the_fast_observation(trained_run: Path, env_id: str,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    def summary() -> dict:
        agent = PolicyAgent(trained_run, greedy=False, seed=3)
        out = asdict(evaluate.evaluate_env(env_id, 4, 10, "full", agent, LocalPlanner(), agent_name="policy"))
        out.pop("wall_s")
        return out

    import gymnasium as gym

    assert evaluate.install_fast_obs(gym.make(env_id).unwrapped)  # the fast path applies to this env
    fast = summary()
    monkeypatch.setattr(evaluate, "install_fast_obs", lambda env: False)  # Minigrid's own gen_obs
    assert summary() == fast
