"""`lgrl-trainer eval` against a planner a second away per decision (issue 17): the rule planner
behind `lgrl-trainer latency-proxy --delay-ms 1000` stands in for an LLM backend at seconds per
decision. Episodes in lanes (`--agent scripted --lanes N`, and `--batch N` for a policy) keep the
policy busy while the planner answers: the results are those of the in-process planner, and the
wall time is a fraction of latency x decisions (one decision at a time would need all of it)."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from lgrl_trainer.planning.planner_process import PlannerProcess
from lgrl_trainer.tools.latency_proxy import LatencyProxy

EVAL = [sys.executable, "-m", "lgrl_trainer.cli", "--log-level", "WARNING", "eval"]
DELAY_S = 1.0
FIGURES = ("episodes", "success_rate", "avg_steps", "planner_calls_per_episode", "planner_errors")


@pytest.fixture(scope="module")
def slow_planner(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    tmp = tmp_path_factory.mktemp("slow")
    with PlannerProcess(tmp / "planner") as planner, LatencyProxy(planner.url, DELAY_S * 1000, tmp / "proxy.log") as proxy:
        yield proxy.url


def evaluate(args: list[str], out: Path) -> dict:
    proc = subprocess.run([*EVAL, *args, "--json", str(out)], capture_output=True, timeout=600)
    assert proc.returncode == 0, proc.stderr.decode()[-3000:]
    return json.loads(out.read_text())


def test_scripted_eval_in_lanes_is_set_by_throughput_not_latency(slow_planner: str, tmp_path: Path) -> None:
    common = ["--env", "MiniGrid-UnlockPickup-v0", "--episodes", "24", "--seed", "7", "--agent", "scripted"]
    local = evaluate(common, tmp_path / "local.json")
    slow = evaluate([*common, "--planner-url", slow_planner, "--lanes", "24"], tmp_path / "slow.json")
    assert {k: slow[k] for k in FIGURES} == {k: local[k] for k in FIGURES}
    decisions = slow["planner_calls_per_episode"] * slow["episodes"]
    assert decisions >= 48 and local["success_rate"] > 0.9
    assert slow["wall_s"] < 0.35 * decisions * DELAY_S, f"{slow['wall_s']} s for {decisions:.0f} decisions"


def test_batched_policy_eval_against_a_slow_planner(slow_planner: str, tmp_path: Path) -> None:
    from lgrl_trainer.cli import main

    run_dir = tmp_path / "run"
    assert main(["train", "--env", "MiniGrid-GoToObject-6x6-N2-v0", "--method", "lgrl", "--frames", "512", "--num-envs", "8",
                 "--rollout-len", "32", "--no-concurrent", "--no-tensorboard", "--run-dir", str(run_dir)]) == 0
    common = ["--checkpoint", str(run_dir), "--env", "MiniGrid-GoToObject-6x6-N2-v0", "--episodes", "16", "--seed", "3",
              "--batch", "16"]
    local = evaluate(common, tmp_path / "local.json")
    slow = evaluate([*common, "--planner-url", slow_planner], tmp_path / "slow.json")
    assert {k: slow[k] for k in FIGURES} == {k: local[k] for k in FIGURES}
    decisions = slow["planner_calls_per_episode"] * slow["episodes"]
    assert slow["wall_s"] < 0.5 * decisions * DELAY_S, f"{slow['wall_s']} s for {decisions:.0f} decisions"
