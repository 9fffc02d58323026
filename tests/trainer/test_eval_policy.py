"""Evaluating a trained policy: the fast observation changes no episode."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import pytest

from lgrl_planner.backends.rule import RuleOptions
from lgrl_trainer.cli import main
from lgrl_trainer.planning.local_planner import LocalPlanner
from lgrl_trainer.runs.policy_agent import PolicyAgent
from lgrl_trainer.tools import evaluate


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


@pytest.mark.parametrize("greedy", [False, True])
def test_batched_eval_does_not_depend_on_the_batch(trained_run: Path, greedy: bool) -> None:
    from lgrl_trainer.runs.policy_agent import BatchedPolicy

    # GoToObject ends an episode on the first toggle or done, so a barely trained policy's
    # episode lengths show every sampled action.
    def summary(slots: int, seed: int = 5) -> dict:
        policy = BatchedPolicy(trained_run, slots, greedy=greedy, seed=seed)
        out = asdict(evaluate.evaluate_env_batched("MiniGrid-GoToObject-6x6-N2-v0", 6, 20, "full", policy, LocalPlanner(),
                                                   slots=slots))
        out.pop("wall_s")
        return out

    one = summary(1)
    assert one["episodes"] == 6 and one["agent"] == "policy"
    assert summary(4) == one and summary(8) == one  # 8 slots for 6 episodes: only 6 are used
    if not greedy:  # the draws are the episode's own: another seed draws others
        assert summary(4, seed=6)["avg_steps"] != one["avg_steps"]


@pytest.mark.parametrize("slots", [8, 40])
def test_a_slots_actions_do_not_depend_on_which_other_slots_act(trained_run: Path, slots: int) -> None:
    """Slot 2 acting alone and acting beside others (with other observations and texts) gets the
    same memory bit for bit and the same actions: a forward over just the acting rows would not
    (its rounding depends on how many there are), and which slots act depends on the planner's
    timing. 40 slots: two blocks of FORWARD_ROWS."""
    import numpy as np
    import torch

    from lgrl_shared.schemas import ObjectRef, Subgoal
    from lgrl_trainer.runs.policy_agent import FORWARD_ROWS, BatchedPolicy

    assert (slots > FORWARD_ROWS) == (slots == 40)
    rng = np.random.default_rng(0)
    alone, crowded = (BatchedPolicy(trained_run, slots, seed=3) for _ in range(2))
    others = [s for s in (0, 5, slots - 1) if s != 2]
    for policy in (alone, crowded):
        for s in range(slots):
            policy.reset_slot(s, episode_seed=100 + s)
    key = Subgoal(verb="pick_up", object=ObjectRef(type="key", color="yellow"), text="pick up the yellow key")
    ball = Subgoal(verb="pick_up", object=ObjectRef(type="ball", color="purple"), text="pick up the purple ball")

    def obs() -> dict:
        return {"image": rng.integers(0, 6, size=(7, 7, 3)).astype(np.uint8), "mission": "use the key to open the door"}

    for _ in range(30):
        mine = obs()
        a = alone.act([(2, mine, key)])
        b = crowded.act([(o, obs(), ball) for o in others[:1]] + [(2, mine, key)] + [(o, obs(), ball) for o in others[1:]])
        assert a[0] == b[1]
        assert torch.equal(alone._memory[2], crowded._memory[2])


def test_batch_is_for_a_checkpoint(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["eval", "--env", "DoorKey5x5", "--episodes", "2", "--batch", "4"]) == 2
    assert "--batch" in capsys.readouterr().err


def test_eval_command_with_batch_writes_the_json(trained_run: Path, tmp_path: Path) -> None:
    import json

    out = tmp_path / "e.json"
    assert main(["eval", "--checkpoint", str(trained_run), "--env", "DoorKey5x5,GoToObj", "--episodes", "3",
                 "--batch", "2", "--json", str(out)]) == 0  # fmt: skip
    rows = json.loads(out.read_text())["results"]
    assert [(r["env"], r["episodes"], r["agent"]) for r in rows] == [
        ("MiniGrid-DoorKey-5x5-v0", 3, "policy"), ("BabyAI-GoToObj-v0", 3, "policy")]
    # Each row says which policy it evaluated, and how far it had trained.
    assert {(r["checkpoint"], r["frames_trained"]) for r in rows} == {(str(trained_run), 512)}


def test_door_subgoals_travel_from_the_run_to_its_evaluation(tmp_path: Path) -> None:
    import argparse
    import json

    run_dir = tmp_path / "doors"
    assert main(["train", "--env", "MiniGrid-KeyCorridorS3R1-v0", "--method", "lgrl", "--frames", "256", "--num-envs", "8",
                 "--rollout-len", "32", "--no-concurrent", "--no-tensorboard", "--door-subgoals", "all",
                 "--approach-subgoals", "--run-dir", str(run_dir)]) == 0  # fmt: skip
    settings = json.loads((run_dir / "run.json").read_text())["settings"]
    assert (settings["door_subgoals"], settings["approach_subgoals"]) == ("all", True)
    parser = argparse.ArgumentParser()
    evaluate.add_arguments(parser)

    def resolved(*extra: str) -> tuple[str, bool]:
        args = parser.parse_args(["--env", "KeyCorridorS3R1", *extra])
        evaluate.check_args(args)
        return args.door_subgoals, args.approach_subgoals

    assert resolved("--checkpoint", str(run_dir)) == ("all", True)  # the subgoals it was trained with
    assert resolved("--checkpoint", str(run_dir), "--door-subgoals", "goal", "--no-approach-subgoals") == ("goal", False)
    assert resolved() == ("goal", False)
    doors, approach = resolved("--checkpoint", str(run_dir))
    planner = evaluate.make_planner(None, RuleOptions(door_subgoals=doors, approach=approach))
    assert isinstance(planner, LocalPlanner) and planner.options == RuleOptions(door_subgoals="all", approach=True)


def test_a_low_temperature_samples_the_most_likely_action(trained_run: Path) -> None:
    """softmax(logits / T): at T=1 the draws spread like the policy's own probabilities; as T falls
    they gather on its most likely action, which a tiny T picks every time (greedy's limit)."""
    import gymnasium as gym

    env = gym.make("MiniGrid-DoorKey-5x5-v0")
    obs, _ = env.reset(seed=0)

    def actions(**kw) -> list[int]:
        agent = PolicyAgent(trained_run, seed=7, **kw)
        out = []
        for _ in range(200):
            agent.reset(env, obs)
            out.append(agent.act(env, obs, None, []))
        return out

    greedy = actions(greedy=True)[0]
    cold = actions(greedy=False, temperature=1e-4)
    assert cold == [greedy] * 200
    warm = actions(greedy=False, temperature=1.0)
    cool = actions(greedy=False, temperature=0.3)
    assert warm.count(greedy) < cool.count(greedy)
    assert len(set(warm)) > 1  # a barely trained policy spreads its draws at T=1


@pytest.mark.parametrize("argv, message", [
    (["--temperature", "0"], "--temperature: a sampling temperature must be a positive number"),
    (["--temperature", "nan"], "--temperature: a sampling temperature must be a positive number"),
    (["--temperature", "0.5", "--greedy"], "applies to a sampled policy only"),
])  # fmt: skip
def test_eval_refuses_a_temperature_it_cannot_use(trained_run: Path, argv: list[str], message: str,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["eval", "--checkpoint", str(trained_run), "--env", "MiniGrid-DoorKey-5x5-v0", "--episodes", "1", *argv])
    assert rc == 2
    assert message in capsys.readouterr().err


def test_eval_records_a_temperature_other_than_one(trained_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "t.json"
    assert main(["eval", "--checkpoint", str(trained_run), "--env", "MiniGrid-DoorKey-5x5-v0", "--episodes", "2",
                 "--batch", "2", "--temperature", "0.5", "--json", str(out)]) == 0  # fmt: skip
    import json

    assert json.loads(out.read_text())["temperature"] == 0.5


@pytest.mark.parametrize("batch", [1, 2])
def test_eval_records_the_batch_that_decides_its_draws(trained_run: Path, tmp_path: Path, batch: int) -> None:
    import json

    out = tmp_path / "b.json"
    assert main(["eval", "--checkpoint", str(trained_run), "--env", "MiniGrid-DoorKey-5x5-v0", "--episodes", "2",
                 "--batch", str(batch), "--json", str(out)]) == 0  # fmt: skip
    row = json.loads(out.read_text())
    assert (row["batch"], row["checkpoint"]) == (batch, str(trained_run)) and "temperature" not in row
