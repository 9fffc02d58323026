"""Completion checks on hand-made situations in real Minigrid envs."""

from __future__ import annotations

import gymnasium as gym
import minigrid  # noqa: F401  (registers the envs)
import numpy as np
import pytest
from minigrid.core.actions import Actions
from minigrid.core.world_object import Ball, Box, Door, Goal, Key

from lgrl_shared.grammar import make_subgoal
from lgrl_trainer.grounding.completion import CompletionCheck, current_view, is_complete
from lgrl_trainer.grounding.world import visible_mask

ENVS = [
    "MiniGrid-UnlockPickup-v0",
    "MiniGrid-DoorKey-5x5-v0",
    "MiniGrid-KeyCorridorS3R1-v0",
    "MiniGrid-GoToObject-8x8-N2-v0",
]
DIRS = ((1, 0), (0, 1), (-1, 0), (0, -1))


@pytest.fixture(params=ENVS)
def env(request):
    e = gym.make(request.param)
    e.reset(seed=3)
    yield e
    e.close()


def clear_spot(env, ahead: int = 1) -> None:
    """Leave the agent where it is, empty-handed, facing the first direction with `ahead` interior
    cells, and empty those cells (KeyCorridorS3R1 is one row: only east and west qualify)."""
    u = env.unwrapped
    x, y = (int(v) for v in u.agent_pos)
    for d, (dx, dy) in enumerate(DIRS):
        cells = [(x + dx * k, y + dy * k) for k in range(1, ahead + 1)]
        if all(0 < cx < u.width - 1 and 0 < cy < u.height - 1 for cx, cy in cells):
            for cx, cy in cells:
                u.grid.set(cx, cy, None)
            u.agent_dir = d
            u.carrying = None
            return
    raise AssertionError("no direction with enough interior cells")


def step(env, action: Actions) -> np.ndarray:
    obs, *_ = env.step(action)
    return obs["image"]


def remove_all(env, obj_type: str) -> None:
    u = env.unwrapped
    for i, o in enumerate(u.grid.grid):
        if o is not None and o.type == obj_type:
            u.grid.grid[i] = None


def test_go_to_object_in_front(env):
    clear_spot(env)
    u = env.unwrapped
    sg = make_subgoal("go_to", "ball", "red")
    assert not is_complete(env, sg)
    u.grid.set(*u.front_pos, Ball("red"))
    assert is_complete(env, sg)
    assert is_complete(env, make_subgoal("go_to", "ball"))  # no colour: any ball
    assert not is_complete(env, make_subgoal("go_to", "ball", "blue"))
    assert not is_complete(env, make_subgoal("go_to", "key", "red"))
    step(env, Actions.left)  # the ball is no longer in front
    assert not is_complete(env, sg)


def test_pick_up_then_drop(env):
    clear_spot(env)
    u = env.unwrapped
    remove_all(env, "key")
    u.grid.set(*u.front_pos, Key("red"))
    pick, drop = make_subgoal("pick_up", "key", "red"), make_subgoal("drop", "key", "red")
    assert not is_complete(env, pick)
    assert not is_complete(env, make_subgoal("pick_up", "key"))
    step(env, Actions.pickup)
    assert u.carrying is not None and u.carrying.type == "key"
    assert is_complete(env, pick)
    assert is_complete(env, make_subgoal("pick_up", "key"))
    assert not is_complete(env, make_subgoal("pick_up", "key", "blue"))
    assert not is_complete(env, drop)  # still carried, and no red key lies anywhere
    step(env, Actions.drop)
    assert u.carrying is None
    assert is_complete(env, drop)
    assert not is_complete(env, pick)


def test_drop_needs_the_object_on_the_floor(env):
    clear_spot(env)
    u = env.unwrapped
    remove_all(env, "ball")
    assert not is_complete(env, make_subgoal("drop", "ball", "green"))  # never carried, not on the floor
    u.carrying = Ball("green")
    assert not is_complete(env, make_subgoal("drop", "ball", "green"))
    u.carrying = Key("green")  # carries something else; the ball is nowhere
    assert not is_complete(env, make_subgoal("drop", "ball", "green"))


def test_open_locked_door_with_key_then_close(env):
    clear_spot(env)
    u = env.unwrapped
    remove_all(env, "door")
    u.grid.set(*u.front_pos, Door("purple", is_locked=True))
    opened, closed = make_subgoal("open", "door", "purple"), make_subgoal("close", "door", "purple")
    assert not is_complete(env, opened)
    assert is_complete(env, closed)  # locked counts as not open
    step(env, Actions.toggle)  # no key: stays locked
    assert not is_complete(env, opened)
    u.carrying = Key("purple")
    step(env, Actions.toggle)
    assert u.grid.get(*u.front_pos).is_open
    assert is_complete(env, opened)
    assert is_complete(env, make_subgoal("open", "door"))
    assert not is_complete(env, closed)
    step(env, Actions.toggle)
    assert is_complete(env, closed)
    assert not is_complete(env, opened)


def test_open_door_elsewhere_needs_every_matching_door(env):
    clear_spot(env)
    u = env.unwrapped
    remove_all(env, "door")
    sg = make_subgoal("open", "door", "blue")
    assert not is_complete(env, sg)  # no such door at all
    a, b = Door("blue", is_open=True), Door("blue", is_open=False)
    u.grid.set(0, 0, a)  # corners: never in front of the agent
    u.grid.set(u.width - 1, u.height - 1, b)
    assert not is_complete(env, sg)
    assert not is_complete(env, make_subgoal("close", "door", "blue"))
    b.is_open = True
    assert is_complete(env, sg)
    # the door in front decides, whatever the others are
    u.grid.set(*u.front_pos, Door("blue", is_open=False))
    assert not is_complete(env, sg)
    assert is_complete(env, make_subgoal("close", "door", "blue"))


def test_open_box_replaces_it_with_contents(env):
    clear_spot(env)
    u = env.unwrapped
    remove_all(env, "box")
    u.grid.set(*u.front_pos, Box("yellow"))
    sg = make_subgoal("open", "box", "yellow")
    assert not is_complete(env, sg)
    step(env, Actions.toggle)
    assert u.grid.get(*u.front_pos) is None
    assert is_complete(env, sg)


def test_search_when_the_object_enters_the_view(env):
    clear_spot(env, ahead=2)
    u = env.unwrapped
    remove_all(env, "ball")
    fx, fy = u.front_pos
    dx, dy = DIRS[u.agent_dir]
    target = (fx + dx, fy + dy)  # two cells ahead
    sg = make_subgoal("search", "ball", "grey")
    image = step(env, Actions.left)
    image = step(env, Actions.left)  # now facing away from the target cell
    u.grid.set(*target, Ball("grey"))
    image = u.gen_obs()["image"]
    assert not is_complete(env, sg, visible_mask(u, image))
    assert not is_complete(env, sg)  # computes the view itself
    step(env, Actions.left)
    image = step(env, Actions.left)  # turned back: the ball two cells ahead is in view
    mask = visible_mask(u, image)
    assert mask[target]
    assert is_complete(env, sg, mask)
    assert is_complete(env, sg)
    assert not is_complete(env, make_subgoal("search", "ball", "red"), mask)


def test_search_counts_a_carried_object(env):
    clear_spot(env)
    env.unwrapped.carrying = Key("blue")
    assert is_complete(env, make_subgoal("search", "key", "blue"), np.zeros((1, 1), dtype=bool))


def test_current_view_matches_the_observation_mask(env):
    u = env.unwrapped
    rng = np.random.default_rng(0)
    for _ in range(30):
        image = step(env, Actions(int(rng.integers(0, 3))))
        np.testing.assert_array_equal(current_view(u), visible_mask(u, image))


def test_go_to_goal_means_standing_on_it():
    env = gym.make("MiniGrid-DoorKey-5x5-v0")
    env.reset(seed=0)
    u = env.unwrapped
    (gx, gy) = next((i % u.width, i // u.width) for i, o in enumerate(u.grid.grid) if o is not None and o.type == "goal")
    u.agent_pos, u.agent_dir = (gx, gy - 1), 1  # north of the goal, facing south
    sg = make_subgoal("go_to", "goal")
    assert isinstance(u.grid.get(*u.front_pos), Goal)
    assert not is_complete(env, sg)
    _, reward, terminated, _, _ = env.step(Actions.forward)
    assert terminated and reward > 0
    assert is_complete(env, sg)


@pytest.mark.parametrize(
    ("verb", "obj_type"),
    [("pick_up", "door"), ("drop", "goal"), ("open", "key"), ("close", "box"), ("close", "ball"), ("pick_up", "wall")],
)
def test_impossible_subgoals_are_rejected(verb, obj_type):
    with pytest.raises(ValueError, match="cannot"):
        CompletionCheck(make_subgoal(verb, obj_type, "red" if obj_type in ("key", "ball", "box", "door") else None))


def test_check_is_resolved_once_and_reused(env):
    clear_spot(env)
    u = env.unwrapped
    check = CompletionCheck(make_subgoal("go_to", "key", "green"))
    assert not check.needs_view
    assert not check(env)
    u.grid.set(*u.front_pos, Key("green"))
    assert check(env)
    assert CompletionCheck(make_subgoal("search", "key", "green")).needs_view


def test_door_check_follows_a_new_episode_grid():
    env = gym.make("MiniGrid-DoorKey-5x5-v0")
    env.reset(seed=0)
    check = CompletionCheck(make_subgoal("open", "door"))
    assert not check(env)  # the yellow door is locked
    u = env.unwrapped
    next(o for o in u.grid.grid if o is not None and o.type == "door").is_open = True
    assert check(env)
    env.reset(seed=1)  # a new Grid with a new, locked door
    assert not check(env)


@pytest.mark.parametrize(("obj_type", "color"), [("key", None), ("door", None), ("ball", "green"), ("box", None), ("wall", None)])
def test_search_from_the_image_equals_search_from_the_mask(env, obj_type, color):
    u = env.unwrapped
    check = CompletionCheck(make_subgoal("search", obj_type, color))
    rng = np.random.default_rng(4)
    answers = set()
    for _ in range(60):
        image = step(env, Actions(int(rng.choice([0, 1, 2, 2, 3]))))
        by_mask = check(env, visible_mask(u, image))
        assert check.seen_in(env, image) == by_mask
        answers.add(by_mask)
    if obj_type == "wall":
        assert answers == {True}
