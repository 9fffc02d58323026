"""`python -m lgrl_trainer.diagnosis failures`: how a policy's episodes end, on a real checkpoint."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import minigrid  # noqa: F401
import pytest
import torch
from minigrid.core.world_object import Door, Key

from lgrl_shared.grammar import subgoal_of
from lgrl_shared.schemas import ObjectRef
from lgrl_trainer.grounding.executor import ScriptedExecutor, shortest_first_actions
from lgrl_trainer.grounding.tracker import SubgoalTracker
from lgrl_trainer.planning.local_planner import LocalPlanner
from lgrl_trainer.runs.episodes import run_episode
from lgrl_trainer.tools.failures import (_AgainstScripted, _ClosingIn, _Watched, ending, first_box_toggle, parse_replace,
                                         reworded, steps_by_subgoal, stuck_action, subgoal_object_state)

RUN = Path(__file__).parent / "data" / "flat-layout-run"  # an lgrl agent trained on GoToObject
MISSION = "go to the red ball"
LEFT, RIGHT, FORWARD, TOGGLE, DONE = 0, 1, 2, 5, 6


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


def test_the_first_box_toggled_open_is_named_by_its_subgoal() -> None:
    steps = [(FORWARD, (1, 1), "red box", "drop the blue key"), (TOGGLE, (1, 1), "blue door", "open the blue door"),
             (TOGGLE, (2, 1), "red box", "drop the blue key"), (TOGGLE, (2, 1), "red box", "pick up the red box")]
    assert first_box_toggle(steps) == "'drop the ... key'"
    assert first_box_toggle(steps[:2]) is None
    assert first_box_toggle([(TOGGLE, (1, 1), "red box", None)]) == "no subgoal"


def test_steps_by_subgoal_runs_repeats_together_and_names_objects_only() -> None:
    steps = [(FORWARD, (4, 3), "grey wall", "go to the red box")] * 3 + [
        (RIGHT, (4, 3), None, "go to the red box"), (TOGGLE, (6, 1), "grey box", "pick up the grey box"),
        (TOGGLE, (6, 1), "grey box", "pick up the grey box"), (FORWARD, (6, 1), None, None)]
    assert steps_by_subgoal(steps) == [
        {"subgoal": "go to the red box", "actions": ["forward at (4, 3) x3", "right at (4, 3)"]},
        {"subgoal": "pick up the grey box", "actions": ["toggle at (6, 1) facing grey box x2"]},
        {"subgoal": None, "actions": ["forward at (6, 1)"]},
    ]


def test_an_episode_is_stuck_on_an_action_taken_ten_times_in_a_row_on_one_cell() -> None:
    pressing = [(RIGHT, (4, 3), None, None)] + [(FORWARD, (4, 3), None, None)] * 10
    assert stuck_action(pressing) == "forward"
    assert stuck_action(pressing[:-1]) is None  # nine in a row
    walking = [(FORWARD, (x, 3), None, None) for x in range(1, 20)]  # one action, a new cell each time
    assert stuck_action(walking) is None
    assert stuck_action([(TOGGLE, (2, 2), "red box", None)] * 12 + pressing) == "toggle"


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


@pytest.mark.parametrize("agent_at,facing,expected", [
    ((1, 1), 0, {FORWARD}),  # key two cells east, facing it: one step then facing it
    ((1, 1), 1, {LEFT}),  # facing south: turn first (forward then left then forward is one more)
    ((1, 2), 0, {FORWARD}),  # under it and to the left: forward twice, turn left (4 the other way)
    ((1, 3), 3, {FORWARD}),  # facing north two rows down: forward, forward, right, forward
    ((3, 3), 2, {RIGHT}),  # two rows below it, facing west: turn right to face north, then forward
    ((2, 1), 0, None),  # already facing it
])
def test_the_first_actions_of_a_cheapest_way_to_face_an_object(
        agent_at: tuple[int, int], facing: int, expected: set[int] | None) -> None:
    env = gym.make("MiniGrid-Empty-5x5-v0")
    env.reset(seed=0)
    u = env.unwrapped
    u.grid.set(3, 1, Key("red"))
    u.agent_pos, u.agent_dir = agent_at, facing
    got = shortest_first_actions(env, ObjectRef(type="key", color="red"))
    assert (None if got is None else set(got)) == expected


def test_no_cheapest_way_through_a_closed_door_or_to_an_object_not_there() -> None:
    env = gym.make("MiniGrid-Empty-5x5-v0")
    env.reset(seed=0)
    u = env.unwrapped
    for y in range(1, 4):  # a wall across the room at x = 2, a closed door in it
        u.grid.set(2, y, Door("blue") if y == 2 else u.grid.get(0, 0))
    u.grid.set(3, 1, Key("red"))
    u.agent_pos, u.agent_dir = (1, 1), 0
    assert shortest_first_actions(env, ObjectRef(type="key", color="red")) is None
    u.grid.get(2, 2).is_open = True
    assert shortest_first_actions(env, ObjectRef(type="key", color="red")) == {RIGHT}
    assert shortest_first_actions(env, ObjectRef(type="ball")) is None


@dataclass
class _OneHot:
    """The scripted executor with a distribution that puts all its weight on the action it takes."""

    inner: ScriptedExecutor
    last_probs: torch.Tensor | None = None

    def reset(self, env, obs) -> None:
        self.inner.reset(env, obs)

    @property
    def stuck(self) -> bool:
        return self.inner.stuck

    def act(self, env, obs, subgoal, plan) -> int:
        action = self.inner.act(env, obs, subgoal, plan)
        self.last_probs = torch.nn.functional.one_hot(torch.tensor(action), 7).float()
        return action


@pytest.mark.parametrize("env_id", ["BabyAI-GoToObj-v0", "MiniGrid-GoToObject-6x6-N2-v0", "MiniGrid-UnlockPickup-v0"])
def test_the_scripted_executor_closes_in_on_what_it_sees_by_shortest_paths(env_id: str) -> None:
    planner = LocalPlanner()
    env = gym.make(env_id)
    closing = _ClosingIn()
    for seed in range(4):
        me = _Watched(_OneHot(ScriptedExecutor(observability="full")), closing_in=closing)
        assert run_episode(env, seed, me, SubgoalTracker(reward_mode="minigrid", observability="full"), planner).success
    env.close()
    report = closing.report()
    assert report["steps"] >= 4
    assert report["p_shortest_path_mean"] == report["taken_on_a_shortest_path"] == report["most_likely_on_a_shortest_path"] == 1.0
    assert sum(c["steps"] for c in report["by_subgoal"].values()) == report["steps"]
    assert all(c["taken_on_a_shortest_path"] == 1.0 for c in report["by_subgoal"].values())
    if env_id == "MiniGrid-UnlockPickup-v0":  # key, door, box: each walked to in view, then acted on at once
        assert {"pick up the ... key", "open the ... door", "pick up the ... box"} <= set(report["by_subgoal"])
        assert {k: (v["steps"], v["p_action_mean"], v["taken"]) for k, v in report["facing_it"].items()} == {
            k: (4, 1.0, 1.0) for k in ("pick up the ... key", "open the ... door", "pick up the ... box")}
    assert _ClosingIn().report() is None


def test_failures_of_a_checkpoint_add_up(tmp_path: Path) -> None:
    out = tmp_path / "report.json"
    done = subprocess.run([sys.executable, "-m", "lgrl_trainer.diagnosis", "failures", "--checkpoint", str(RUN),
                           "--env", "GoToObject", "--episodes", "6", "--json", str(out), "--show", "2"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads(out.read_text())
    assert report["env"] == "MiniGrid-GoToObject-6x6-N2-v0" and report["episodes"] == 6
    assert sum(report["endings"].values()) == 6
    assert report["success_rate"] == report["endings"].get("success", 0) / 6
    assert sum(int(v.split("/")[1]) for v in report["success_by_start_distance"].values()) == 6
    assert json.loads(done.stdout) == report
    boxes = report["boxes_toggled_open"]
    assert boxes["failures"] == sum(boxes["failures_by_subgoal"].values()) <= 6 - report["endings"].get("success", 0)
    against = report["successes_against_scripted"]
    assert (against is None) == (report["endings"].get("success", 0) == 0)
    closing = report["closing_in_on_a_visible_object"]
    assert closing is not None and closing["steps"] > 0  # GoToObject's objects are in view from the start
    assert all(0.0 <= closing[k] <= 1.0 for k in ("p_shortest_path_mean", "taken_on_a_shortest_path", "most_likely_on_a_shortest_path"))
    failed = 6 - report["endings"].get("success", 0)
    assert sum(report["failures_stuck_on_one_action"].values()) <= failed
    assert len(report["failed_episodes"]) == min(2, failed)
    for episode in report["failed_episodes"]:
        assert episode["ending"] != "success" and episode["subgoals"] and all(e["actions"] for e in episode["subgoals"])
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


@pytest.mark.parametrize("text,expected", [
    ("box=ball", ("box", "ball")),
    ("red box=", ("red box", "")),  # a word can be taken out
    ("a=b=c", ("a", "b=c")),
    (None, None),
])
def test_mission_replace_reads_old_equals_new(text: str | None, expected: tuple[str, str] | None) -> None:
    assert parse_replace(text) == expected


def test_a_reworded_policy_reads_the_new_mission_and_the_same_subgoal() -> None:
    from lgrl_trainer.runs.policy_agent import PolicyAgent

    policy = reworded(PolicyAgent(RUN, greedy=False), "ball", "box")
    subgoal = subgoal_of("go_to", ObjectRef(type="ball", color="red"))
    assert policy.text_key({"mission": "go to the red ball"}, subgoal) == ("go to the red box", "go to the red ball")


@pytest.mark.parametrize("bad", ["box", "=ball"])
def test_a_mission_replace_without_old_equals_new_is_refused(bad: str) -> None:
    done = subprocess.run([sys.executable, "-m", "lgrl_trainer.diagnosis", "failures", "--checkpoint", str(RUN),
                           "--env", "GoToObject", "--mission-replace", bad], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "expected OLD=NEW" in done.stderr and "Traceback" not in done.stderr
