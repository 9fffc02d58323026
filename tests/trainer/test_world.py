"""WorldState from live envs: full and partial views, visibility, cell codes, agent state."""

from __future__ import annotations

import gymnasium as gym
import minigrid  # noqa: F401  (registers the envs)
import numpy as np
import pytest
from minigrid.core.actions import Actions as A

from lgrl_trainer.grounding.world import SeenMap, decode_cell, view_cells, visible_mask, world_state

ENVS = [
    "MiniGrid-UnlockPickup-v0",
    "MiniGrid-DoorKey-5x5-v0",
    "MiniGrid-KeyCorridorS3R1-v0",
    "MiniGrid-KeyCorridorS3R2-v0",
    "MiniGrid-GoToObject-8x8-N2-v0",
]

# seed 0 of each env: every door/key/ball/box/goal as (type, colour, pos, state), read off
# env.pprint_grid() by hand.
FULL_OBJECTS = {
    "MiniGrid-UnlockPickup-v0": {
        ("box", "purple", (8, 1), None),
        ("key", "green", (4, 3), None),
        ("door", "green", (5, 4), "locked"),
    },
    "MiniGrid-DoorKey-5x5-v0": {
        ("key", "yellow", (1, 2), None),
        ("door", "yellow", (2, 1), "locked"),
        ("goal", None, (3, 3), None),
    },
    "MiniGrid-KeyCorridorS3R1-v0": {
        ("key", "yellow", (1, 1), None),
        ("door", "blue", (2, 1), "closed"),
        ("door", "yellow", (4, 1), "locked"),
        ("ball", "purple", (5, 1), None),
    },
    "MiniGrid-KeyCorridorS3R2-v0": {
        ("door", "yellow", (2, 1), "closed"),
        ("door", "yellow", (4, 1), "closed"),
        ("key", "purple", (1, 3), None),
        ("door", "red", (2, 3), "closed"),
        ("door", "purple", (4, 3), "locked"),
        ("ball", "purple", (5, 3), None),
    },
    "MiniGrid-GoToObject-8x8-N2-v0": {
        ("box", "purple", (4, 2), None),
        ("key", "blue", (1, 6), None),
    },
}
AGENTS = {  # seed 0: (pos, dir)
    "MiniGrid-UnlockPickup-v0": ((3, 3), "north"),
    "MiniGrid-DoorKey-5x5-v0": ((1, 3), "west"),
    "MiniGrid-KeyCorridorS3R1-v0": ((3, 1), "south"),
    "MiniGrid-KeyCorridorS3R2-v0": ((3, 2), "east"),
    "MiniGrid-GoToObject-8x8-N2-v0": ((4, 4), "north"),
}


def tuples(ws):
    return {(o.type, o.color, tuple(o.pos), o.state) for o in ws.objects}


@pytest.mark.parametrize("env_id", ENVS)
def test_full_lists_every_object_with_its_state(env_id):
    env = gym.make(env_id)
    env.reset(seed=0)
    ws = world_state(env, "full")
    assert tuples(ws) == FULL_OBJECTS[env_id]
    assert (tuple(ws.agent.pos), ws.agent.dir, ws.agent.carrying) == (*AGENTS[env_id], None)
    assert ws.env_id == env_id and ws.observability == "full" and ws.step == 0
    assert ws.max_steps == env.unwrapped.max_steps and ws.mission == env.unwrapped.mission
    assert "?" not in "".join(ws.cells)


def test_cells_codes_doorkey():
    env = gym.make("MiniGrid-DoorKey-5x5-v0")
    env.reset(seed=0)
    assert world_state(env, "full").cells == ["#####", "#.D.#", "#K#.#", "#.#G#", "#####"]


def test_partial_starts_with_the_first_view_unlockpickup():
    # agent (3, 3) facing north: the view spans x 0..6, y 0..3; the wall x=5 hides x=6.
    env = gym.make("MiniGrid-UnlockPickup-v0")
    obs, _ = env.reset(seed=0)
    seen = SeenMap()
    seen.reset(env, obs["image"])
    ws = world_state(env, "partial", seen)
    assert ws.cells == [
        "######?????",
        "#....#?????",
        "#....#?????",
        "#...K#?????",
        "???????????",
        "???????????",
    ]
    assert [(o.type, o.color, tuple(o.pos), o.visible) for o in ws.objects] == [("key", "green", (4, 3), True)]


def test_closed_doors_hide_what_is_behind_them():
    env = gym.make("MiniGrid-KeyCorridorS3R1-v0")
    obs, _ = env.reset(seed=0)
    seen = SeenMap()
    seen.reset(env, obs["image"])
    ws = world_state(env, "partial", seen)
    assert ws.cells == ["???????", "??D.D??", "??###??"]
    assert {(o.type, o.color) for o in ws.objects} == {("door", "blue"), ("door", "yellow")}


@pytest.mark.parametrize("env_id", ENVS)
def test_partial_grows_and_agrees_with_full(env_id):
    env = gym.make(env_id)
    obs, _ = env.reset(seed=0)
    seen = SeenMap()
    seen.reset(env, obs["image"])
    rng = np.random.default_rng(0)
    before = seen.seen.copy()
    assert (before == seen.visible).all()  # the first view is all that is known
    grew = False
    for _ in range(40):
        obs, *_, = env.step(int(rng.integers(0, 3)))
        seen.update(env, obs["image"])
        assert (seen.seen >= before).all() and (seen.seen >= seen.visible).all()
        grew |= bool((seen.seen > before).any())
        before = seen.seen.copy()
        part, full = world_state(env, "partial", seen), world_state(env, "full", seen)
        assert tuples(part) <= tuples(full)
        for y, (prow, frow) in enumerate(zip(part.cells, full.cells)):
            for x, (p, f) in enumerate(zip(prow, frow)):
                assert p == ("?" if not seen.seen[x, y] else f)
        for o in part.objects:
            assert seen.seen[o.pos] and o.visible == bool(seen.visible[o.pos])
    assert grew
    seen.reset(env, env.reset(seed=1)[0]["image"])  # a new episode forgets
    assert (seen.seen == seen.visible).all()


@pytest.mark.parametrize("env_id", ENVS)
def test_visible_mask_matches_minigrid_agent_sees(env_id):
    env = gym.make(env_id)
    obs, _ = env.reset(seed=2)
    u = env.unwrapped
    rng = np.random.default_rng(1)
    for _ in range(25):
        mask = visible_mask(u, obs["image"])
        for y in range(u.height):
            for x in range(u.width):
                if u.grid.get(x, y) is not None and (x, y) != tuple(u.agent_pos):
                    assert mask[x, y] == u.agent_sees(x, y), (x, y)
        obs, *_ = env.step(int(rng.integers(0, 3)))


@pytest.mark.parametrize("env_id", ENVS)
def test_view_cells_match_minigrid_view_coords(env_id):
    env = gym.make(env_id)
    env.reset(seed=0)
    u = env.unwrapped
    for d in range(4):
        u.agent_dir = d
        xs, ys = view_cells(u)
        for i in range(u.agent_view_size):
            for j in range(u.agent_view_size):
                assert u.get_view_coords(xs[i, j], ys[i, j]) == (i, j)  # Minigrid's absolute -> view
        # the agent's own cell is the bottom-middle of its view
        assert (xs[u.agent_view_size // 2, -1], ys[u.agent_view_size // 2, -1]) == tuple(u.agent_pos)


def test_agent_carrying_and_door_states_follow_actions():
    env = gym.make("MiniGrid-DoorKey-5x5-v0")
    obs, _ = env.reset(seed=0)
    seen = SeenMap()
    seen.reset(env, obs["image"])
    dirs = []
    for action in (A.right, A.pickup, A.forward, A.forward, A.right, A.toggle, A.forward):
        obs, *_ = env.step(action)
        seen.update(env, obs["image"])
        dirs.append(world_state(env, "full").agent.dir)
    assert dirs == ["north", "north", "north", "north", "east", "east", "east"]
    ws = world_state(env, "partial", seen)
    assert ws.agent.carrying is not None and (ws.agent.carrying.type, ws.agent.carrying.color) == ("key", "yellow")
    assert tuple(ws.agent.pos) == (2, 1)  # standing in the open doorway
    assert ("door", "yellow", (2, 1), "open") in tuples(ws)
    assert ws.cells[1][2] == "D"  # cells agree with objects under the agent too
    assert ("key", "yellow", (1, 2), None) not in tuples(ws)  # carried, no longer on the floor
    assert ws.step == 7


def test_partial_needs_a_seen_map():
    env = gym.make("MiniGrid-DoorKey-5x5-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="SeenMap"):
        world_state(env, "partial")


def test_decode_cell():
    assert decode_cell(np.array([4, 4, 2])) == ("door", "yellow", "locked")
    assert decode_cell(np.array([5, 0, 0])) == ("key", "red", "open")
