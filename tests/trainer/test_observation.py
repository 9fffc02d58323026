"""The fast observation is Minigrid's, bit for bit: same image (values, dtype, shape), direction
and mission, over random episodes of envs with walls, doors, carried objects, see-through views
and other view sizes."""

from __future__ import annotations

import gymnasium as gym
import minigrid  # noqa: F401
import numpy as np
import pytest
from lgrl_trainer.grounding.observation import egocentric_obs, install_fast_obs, view_table
from minigrid.minigrid_env import MiniGridEnv

ENVS = [
    ("MiniGrid-UnlockPickup-v0", {}),
    ("MiniGrid-DoorKey-5x5-v0", {}),
    ("MiniGrid-KeyCorridorS3R3-v0", {}),
    ("MiniGrid-GoToObject-6x6-N2-v0", {}),  # see_through_walls
    ("BabyAI-GoToObj-v0", {}),
    ("MiniGrid-ObstructedMaze-1Dlhb-v0", {}),
    ("MiniGrid-LavaCrossingS9N1-v0", {}),
    ("MiniGrid-Empty-8x8-v0", {"agent_view_size": 3}),
    ("MiniGrid-DoorKey-8x8-v0", {"agent_view_size": 9}),
]


def _same(a: dict, b: dict) -> bool:
    return (
        a["image"].dtype == b["image"].dtype
        and a["image"].shape == b["image"].shape
        and np.array_equal(a["image"], b["image"])
        and a["direction"] == b["direction"]
        and a["mission"] == b["mission"]
    )


@pytest.mark.parametrize("env_id,kwargs", ENVS)
def test_fast_obs_equals_minigrid_gen_obs_on_random_episodes(env_id: str, kwargs: dict) -> None:
    env = gym.make(env_id, **kwargs).unwrapped
    env.reset(seed=7)
    rng = np.random.default_rng(0)
    carried = 0
    for _ in range(1500):
        assert _same(MiniGridEnv.gen_obs(env), egocentric_obs(env))
        _, _, term, trunc, _ = env.step(int(rng.integers(env.action_space.n)))
        carried += env.carrying is not None
        if term or trunc:
            env.reset()
    if env_id == "MiniGrid-DoorKey-5x5-v0":
        assert carried > 0  # the carried-object branch was exercised


@pytest.mark.parametrize("env_id", ["MiniGrid-UnlockPickup-v0", "MiniGrid-GoToObject-6x6-N2-v0"])
def test_installed_env_steps_exactly_like_the_stock_env(env_id: str) -> None:
    stock, fast = gym.make(env_id).unwrapped, gym.make(env_id).unwrapped
    assert install_fast_obs(fast)
    a, _ = stock.reset(seed=3)
    b, _ = fast.reset(seed=3)
    assert _same(a, b)
    rng = np.random.default_rng(1)
    for _ in range(600):
        action = int(rng.integers(7))
        a, ra, ta, ua, _ = stock.step(action)
        b, rb, tb, ub, _ = fast.step(action)
        assert _same(a, b) and (ra, ta, ua) == (rb, tb, ub)
        assert b["image"].flags.writeable and b["image"].flags.c_contiguous
        if ta or ua:
            a, _ = stock.reset()
            b, _ = fast.reset()
            assert _same(a, b)


def test_envs_that_observe_their_own_way_keep_their_code() -> None:
    class OwnObs(type(gym.make("MiniGrid-Empty-5x5-v0").unwrapped)):
        def gen_obs(self):
            return super().gen_obs()

    env = OwnObs()
    assert not install_fast_obs(env)
    assert "gen_obs" not in vars(env)


@pytest.mark.parametrize("view", [3, 5, 7])
def test_view_table_is_a_permutation_of_the_slice(view: int) -> None:
    for table in view_table(view):
        assert sorted(table) == [(i, j) for i in range(view) for j in range(view)]
