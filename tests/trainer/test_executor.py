"""The scripted executor on seeded Minigrid envs: each verb reaches its completion, by short paths."""

from __future__ import annotations

import gymnasium as gym
import minigrid  # noqa: F401
import pytest

from lgrl_shared.grammar import make_subgoal
from lgrl_trainer.grounding.completion import is_complete
from lgrl_trainer.grounding.executor import DONE, TOGGLE, ScriptedExecutor
from lgrl_trainer.grounding.world import SeenMap, visible_mask


def drive(env, executor, subgoal, plan=(), limit=200):
    """Act on one subgoal until it holds; returns the actions taken."""
    u = env.unwrapped
    obs = u.gen_obs()
    actions = []
    for _ in range(limit):
        if is_complete(env, subgoal, visible_mask(u, obs["image"])):
            return actions
        a = executor.act(env, obs, subgoal, plan or [subgoal])
        actions.append(a)
        obs, _, term, trunc, _ = env.step(a)
        if term or trunc:
            break
    assert is_complete(env, subgoal, visible_mask(u, obs["image"])), f"{subgoal.text} not done after {actions}"
    return actions


def fresh(env_id, seed, observability="full"):
    env = gym.make(env_id)
    obs, _ = env.reset(seed=seed)
    ex = ScriptedExecutor(observability=observability)
    ex.reset(env, obs)
    return env, ex


@pytest.mark.parametrize("observability", ["full", "partial"])
@pytest.mark.parametrize("seed", range(5))
def test_unlockpickup_by_subgoals(observability, seed):
    env, ex = fresh("MiniGrid-UnlockPickup-v0", seed, observability)
    u = env.unwrapped
    box = u.obj
    door = next(o for o in u.grid.grid if o is not None and o.type == "door")
    plan = [
        make_subgoal("pick_up", "key", door.color),
        make_subgoal("open", "door", door.color),
        make_subgoal("drop", "key", door.color),
        make_subgoal("pick_up", "box", box.color),
    ]
    total = 0
    for i, sg in enumerate(plan):
        total += len(drive(env, ex, sg, plan[i:]))
    assert u.carrying is box
    assert total <= 40  # BabyAI's exploring bot averages about 20 here


def test_gotodoor_never_toggles_and_ends_with_done():
    for seed in range(10):
        env, ex = fresh("MiniGrid-GoToDoor-8x8-v0", seed)
        u = env.unwrapped
        sg = make_subgoal("go_to", "door", u.target_color)
        actions = drive(env, ex, sg)
        assert TOGGLE not in actions
        obs = u.gen_obs()
        assert ex.act(env, obs, sg, [sg]) == DONE
        _, reward, term, _, _ = env.step(DONE)
        assert term and reward > 0


def test_go_to_is_a_shortest_path_in_an_empty_room():
    env, ex = fresh("BabyAI-GoToObj-v0", 0)
    u = env.unwrapped
    target = next(o for o in u.grid.grid if o is not None and o.type in ("key", "ball", "box"))
    actions = drive(env, ex, make_subgoal("go_to", target.type, target.color))
    # forward moves needed: Manhattan distance to some cell next to the target, turns at most 3
    tx, ty = target.cur_pos
    ax, ay = u.agent_pos
    assert len(actions) <= abs(tx - ax) + abs(ty - ay) - 1 + 3


@pytest.mark.parametrize("seed", range(5))
def test_drop_leaves_the_doorway_free(seed):
    env, ex = fresh("MiniGrid-BlockedUnlockPickup-v0", seed)
    u = env.unwrapped
    ball = next(o for o in u.grid.grid if o is not None and o.type == "ball")
    door = next(o for o in u.grid.grid if o is not None and o.type == "door")
    drive(env, ex, make_subgoal("pick_up", "ball", ball.color))
    later = [make_subgoal("pick_up", "key", door.color), make_subgoal("open", "door", door.color)]
    drive(env, ex, make_subgoal("drop", "ball", ball.color), [make_subgoal("drop", "ball", ball.color), *later])
    dx, dy = door.cur_pos
    for n in ((dx - 1, dy), (dx + 1, dy), (dx, dy - 1), (dx, dy + 1)):
        assert u.grid.get(*n) is not ball, "the ball was dropped next to the door"
    for i, sg in enumerate(later):
        drive(env, ex, sg, later[i:])
    assert door.is_open


def test_partial_search_explores_until_the_object_is_seen():
    env, ex = fresh("MiniGrid-KeyCorridorS3R3-v0", 1, "partial")
    u = env.unwrapped
    key = next(o for o in u.grid.grid if o is not None and o.type == "key")
    sg = make_subgoal("search", "key", key.color)
    drive(env, ex, sg, limit=150)
    seen = SeenMap()
    seen.reset(u, u.gen_obs()["image"])
    assert seen.visible[key.cur_pos[0], key.cur_pos[1]]


def test_unreachable_subgoal_reports_stuck():
    env, ex = fresh("MiniGrid-UnlockPickup-v0", 0)
    u = env.unwrapped
    sg = make_subgoal("pick_up", "box", u.obj.color)  # behind the locked door, no key in hand
    ex.act(env, u.gen_obs(), sg, [sg])
    assert ex.stuck
