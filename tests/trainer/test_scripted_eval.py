"""Issue 2's check at CI size: the rule planner + scripted executor succeed on every env of the
curriculum, under both observabilities; and `lgrl-trainer eval --agent scripted` end to end.

The full check (1000 seeds per env) is in results/scripted_eval/README.md.
"""

from __future__ import annotations

import json

import pytest

from lgrl_planner.backends.rule import RuleOptions
from lgrl_trainer.cli import main
from lgrl_trainer.grounding.executor import ScriptedExecutor
from lgrl_trainer.planning.local_planner import LocalPlanner
from lgrl_trainer.rl.config import GROUNDING_ENVS
from lgrl_trainer.tools.evaluate import evaluate_env, wilson_interval

ENVS = list(GROUNDING_ENVS)
EPISODES = 40  # per env and observability: 26 runs stay within the suite's time budget
SEED = 1000  # seeds beyond the 0-999 of the full check, so the two do not overlap


@pytest.mark.parametrize("observability", ["full", "partial"])
@pytest.mark.parametrize("env_id", ENVS)
def test_scripted_agent_succeeds(env_id, observability):
    s = evaluate_env(env_id, EPISODES, SEED, observability, ScriptedExecutor(observability=observability), LocalPlanner())
    assert s.success_rate >= 0.99, s
    assert s.planner_errors == 0
    assert s.planner_calls_per_episode >= 1


# The transfer curriculum's and zero-shot envs, which the door_subgoals option was made for.
DOOR_ENVS = ["MiniGrid-GoToDoor-5x5-v0", "MiniGrid-GoToObject-6x6-N2-v0", "MiniGrid-KeyCorridorS3R1-v0",
             "MiniGrid-KeyCorridorS3R2-v0", "MiniGrid-KeyCorridorS3R3-v0", "BabyAI-GoToObj-v0", "MiniGrid-UnlockPickup-v0"]


@pytest.mark.parametrize("rules", [RuleOptions(door_subgoals="all"), RuleOptions(door_subgoals="all", approach=True)],
                         ids=["doors", "doors+approach"])
@pytest.mark.parametrize("env_id", DOOR_ENVS)
def test_scripted_agent_succeeds_with_finer_rule_plans(env_id, rules):
    s = evaluate_env(env_id, EPISODES, SEED, "full", ScriptedExecutor(observability="full"), LocalPlanner(rules))
    assert s.success_rate >= 0.99, s
    assert s.planner_errors == 0


def test_wilson_interval_exact():
    lo, hi = wilson_interval(990, 1000)
    assert lo == pytest.approx(0.98168, abs=1e-4) and hi == pytest.approx(0.99457, abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_eval_cli_writes_json(tmp_path, capsys):
    out = tmp_path / "one.json"
    rc = main(["eval", "--env", "MiniGrid-UnlockPickup-v0", "--episodes", "5", "--agent", "scripted",
               "--observability", "partial", "--seed", "3", "--json", str(out)])
    assert rc == 0
    data = json.loads(out.read_text())
    assert {"env", "episodes", "success_rate", "avg_steps"} <= data.keys()
    assert data["env"] == "MiniGrid-UnlockPickup-v0" and data["episodes"] == 5 and data["seed"] == 3
    assert data["observability"] == "partial" and data["success_rate"] == 1.0 and data["backend"] == "rule"
    assert "MiniGrid-UnlockPickup-v0" in capsys.readouterr().out

    many = tmp_path / "many.json"
    assert main(["eval", "--env", "BabyAI-GoToObj-v0,MiniGrid-Unlock-v0", "--episodes", "3", "--json", str(many)]) == 0
    rows = json.loads(many.read_text())["results"]
    assert [r["env"] for r in rows] == ["BabyAI-GoToObj-v0", "MiniGrid-Unlock-v0"]
