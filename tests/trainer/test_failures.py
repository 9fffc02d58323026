"""`python -m lgrl_trainer.diagnosis failures`: how a policy's episodes end, on a real checkpoint."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import minigrid  # noqa: F401
import pytest
from minigrid.core.world_object import Key

from lgrl_shared.grammar import subgoal_of
from lgrl_shared.schemas import ObjectRef
from lgrl_trainer.grounding.executor import ScriptedExecutor
from lgrl_trainer.grounding.tracker import SubgoalTracker
from lgrl_trainer.planning.local_planner import LocalPlanner
from lgrl_trainer.runs.episodes import run_episode
from lgrl_trainer.tools.failures import _AgainstScripted, _Watched, ending, subgoal_object_state

RUN = Path(__file__).parent / "data" / "flat-layout-run"  # an lgrl agent trained on GoToObject
MISSION = "go to the red ball"
DONE, TOGGLE, FORWARD = 6, 5, 2


@pytest.mark.parametrize("success,steps,last,expected", [
    (True, 5, (DONE, (1, 1), "red ball", "go to the red ball"), "success"),
    (False, 180, (FORWARD, (1, 1), None, "go to the red ball"), "timeout on 'go to the ... ball'"),
    (False, 180, (FORWARD, (1, 1), None, None), "timeout without a subgoal"),
    (False, 7, (DONE, (1, 1), "red ball", "go to the red ball"), "done facing the mission's object"),
    (False, 7, (DONE, (1, 1), "blue key", "go to the red ball"), "done facing an object not the mission's"),
    (False, 7, (TOGGLE, (1, 1), None, "go to the red ball"), "toggle facing nothing"),
    (False, 7, (TOGGLE, (1, 1), "grey wall", "go to the red ball"), "toggle facing wall"),
    (False, 7, (FORWARD, (1, 1), None, "go to the red ball"), "other (forward)"),
])
def test_each_ending_has_its_category(success: bool, steps: int, last: tuple, expected: str) -> None:
    assert ending(MISSION, success, steps, 180, last) == expected


@pytest.mark.parametrize("agent_at,key_at,expected", [
    ((1, 1), (3, 2), (3, True)),  # ahead of the agent, which faces east: in view
    ((3, 2), (1, 1), (3, False)),  # behind it: the view cone looks ahead only
])
def test_the_object_of_a_timed_out_subgoal_is_placed_and_seen_or_not(
        agent_at: tuple[int, int], key_at: tuple[int, int], expected: tuple[int, bool]) -> None:
    env = gym.make("MiniGrid-Empty-5x5-v0")
    env.reset(seed=0)
    u = env.unwrapped
    u.agent_pos, u.agent_dir = agent_at, 0
    u.grid.set(*key_at, Key("red"))
    assert subgoal_object_state(env, subgoal_of("go_to", ObjectRef(type="key", color="red"))) == expected
    assert subgoal_object_state(env, subgoal_of("go_to", ObjectRef(type="key", color="blue"))) is None
    assert subgoal_object_state(env, None) is None


def test_failures_of_a_checkpoint_add_up(tmp_path: Path) -> None:
    out = tmp_path / "report.json"
    done = subprocess.run([sys.executable, "-m", "lgrl_trainer.diagnosis", "failures", "--checkpoint", str(RUN),
                           "--env", "GoToObject", "--episodes", "6", "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads(out.read_text())
    assert report["env"] == "MiniGrid-GoToObject-6x6-N2-v0" and report["episodes"] == 6
    assert sum(report["endings"].values()) == 6
    assert report["success_rate"] == report["endings"].get("success", 0) / 6
    assert sum(int(v.split("/")[1]) for v in report["success_by_start_distance"].values()) == 6
    assert json.loads(done.stdout) == report
    against = report["successes_against_scripted"]
    assert (against is None) == (report["endings"].get("success", 0) == 0)
    for how, where in report["timeouts_object_at_the_end"].items():
        assert how.startswith("timeout on") and sum(where["in_view"].values()) == sum(where["distance"].values()) <= report["endings"][how]


@pytest.mark.parametrize("env_id", ["MiniGrid-GoToObject-6x6-N2-v0", "BabyAI-GoToObj-v0", "MiniGrid-KeyCorridorS3R1-v0"])
def test_the_scripted_executor_against_itself_takes_no_extra_step(env_id: str) -> None:
    # Its own successes fed in as the policy's: the same steps and actions, seed for seed.
    planner = LocalPlanner()
    env = gym.make(env_id)
    against = _AgainstScripted(planner, "partial")
    played = []
    for seed in range(3):
        me = _Watched(ScriptedExecutor(observability="partial"))
        result = run_episode(env, seed, me, SubgoalTracker(reward_mode="minigrid", observability="partial"), planner)
        assert result.success
        played.append(result.steps)
        against.add(env, seed, result.steps, [a for a, *_ in me.steps])
    env.close()
    report = against.report()
    assert report["successes"] == 3 and report["agent_steps_mean"] == report["scripted_steps_mean"] == sum(played) / 3
    assert report["extra_steps_quartiles"] == [0, 0, 0] and report["extra_steps_max"] == 0
    assert report["agent_actions_per_success"] == report["scripted_actions_per_success"]
    # every step is an action; a stuck executor's action that runs.episodes sets aside for a new
    # subgoal (KeyCorridor: a search with nothing left) is counted too
    assert sum(report["agent_actions_per_success"].values()) >= sum(played) / 3 - 0.01
    assert _AgainstScripted(planner, "partial").report() is None


def test_failures_without_a_run_dir_is_one_line(tmp_path: Path) -> None:
    done = subprocess.run([sys.executable, "-m", "lgrl_trainer.diagnosis", "failures", "--checkpoint", str(tmp_path),
                           "--env", "GoToObject"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "not a run directory" in done.stderr and "Traceback" not in done.stderr
