"""Completion checks of issue 18's subgoal forms on a live Minigrid env, exact: put-next (BabyAI's
rule: the drop that puts it next to the target), BabyAI locations (fixed at the episode's start, by
object identity), `open the box` (one box of several), and the tracker's handling of a mission the
planner refuses (no retries)."""

from __future__ import annotations

import gymnasium as gym
import minigrid  # noqa: F401
import pytest
from minigrid.core.world_object import Ball, Box, Key

from lgrl_shared.grammar import subgoal_of
from lgrl_shared.schemas import ObjectRef
from lgrl_trainer.grounding.completion import CompletionCheck
from lgrl_trainer.grounding.executor import DROP, PICKUP, TOGGLE
from lgrl_trainer.grounding.locations import StartLocations
from lgrl_trainer.grounding.tracker import SubgoalTracker


def room(mission: str = "get to the green goal square"):
    """An 8x8 Empty room with nothing but walls; the agent at (3, 3) facing east."""
    env = gym.make("MiniGrid-Empty-8x8-v0")
    env.reset(seed=0)
    u = env.unwrapped
    u.grid.set(6, 6, None)  # no goal square: nothing ends the episode
    u.agent_pos, u.agent_dir = (3, 3), 0
    u.mission = mission
    return env, u


PUT = subgoal_of("put_next", ObjectRef(type="ball", color="red"), ObjectRef(type="key", color="blue"))


def test_put_next_completes_on_the_drop_next_to_the_target() -> None:
    env, u = room()
    u.grid.set(5, 3, Key("blue"))  # the agent drops into (4, 3), next to it
    u.carrying = Ball("red")
    check = CompletionCheck(PUT, env)
    assert not check(env)  # carried: noted, not done
    env.step(DROP)
    assert check(env)


def test_put_next_elsewhere_or_without_carrying_is_not_done() -> None:
    env, u = room()
    u.grid.set(6, 1, Key("blue"))  # far from the drop cell
    u.carrying = Ball("red")
    check = CompletionCheck(PUT, env)
    assert not check(env)
    env.step(DROP)
    assert not check(env)
    # A red ball already lying next to a blue key, never carried since the subgoal was set.
    env2, u2 = room()
    u2.grid.set(5, 3, Key("blue"))
    u2.grid.set(4, 3, Ball("red"))
    assert not CompletionCheck(PUT, env2)(env2)


@pytest.mark.parametrize(("loc", "picked"), [("front", (5, 3)), ("behind", (1, 3)), ("left", (3, 1)), ("right", (3, 5))])
def test_locations_are_fixed_at_the_start_by_identity(loc: str, picked: tuple[int, int]) -> None:
    env, u = room("pick up a ball " + {"front": "in front of you", "behind": "behind you"}.get(loc, f"on your {loc}"))
    balls = {pos: Ball("red") for pos in ((5, 3), (1, 3), (3, 1), (3, 5))}
    for pos, ball in balls.items():
        u.grid.set(*pos, ball)
    locations = StartLocations()
    locations.reset(env)
    check = CompletionCheck(subgoal_of("pick_up", ObjectRef(type="ball", color="red", loc=loc)), env, locations)
    for pos, ball in balls.items():
        u.carrying = ball
        assert check(env) == (pos == picked), (loc, pos)
    # The agent turning or walking later changes nothing: the start fixed them.
    u.agent_pos, u.agent_dir = (2, 2), 2
    u.carrying = balls[picked]
    assert check(env)


def test_a_located_subgoal_needs_the_start_locations() -> None:
    with pytest.raises(ValueError, match="StartLocations"):
        CompletionCheck(subgoal_of("go_to", ObjectRef(type="ball", loc="front")))


def test_open_the_box_is_done_when_one_of_several_is_opened() -> None:
    env, u = room()
    u.grid.set(4, 3, Box("grey", contains=Key("red")))
    u.grid.set(1, 1, Box("grey"))
    check = CompletionCheck(subgoal_of("open", ObjectRef(type="box", color="grey")), env)
    assert not check(env)
    env.step(TOGGLE)  # the box in front turns into its key
    assert u.grid.get(4, 3).type == "key"
    assert check(env)


def test_pick_up_after_the_box_is_opened() -> None:
    env, u = room()
    u.grid.set(4, 3, Box("grey", contains=Key("red")))
    env.step(TOGGLE)
    env.step(PICKUP)
    assert CompletionCheck(subgoal_of("pick_up", ObjectRef(type="key", color="red")))(env)


def test_tracker_stops_asking_for_a_refused_mission() -> None:
    env = gym.make("MiniGrid-Playground-v0")
    obs, _ = env.reset(seed=0)
    tracker = SubgoalTracker(reward_mode="minigrid", observability="full")
    tracker.reset(env, obs)
    assert tracker.needs_plan
    assert tracker.plan_failed() == 0  # no retry later: the mission itself was refused
    for _ in range(300):
        obs, r, term, trunc, _ = env.step(0)
        st = tracker.step(env, obs, r, term, trunc)
        assert not st.needs_plan
        if term or trunc:
            break
