"""Reward maths against values computed by hand."""

from __future__ import annotations

import gymnasium as gym
import minigrid  # noqa: F401  (registers the envs)
import pytest
from minigrid.core.actions import Actions

from lgrl_trainer.grounding.rewards import (
    RewardConfig,
    minigrid_reward,
    mission_reward,
    reward_mode_for,
    subgoal_reward,
)

EXACT = {"abs": 1e-12}


@pytest.mark.parametrize(
    ("success", "steps", "max_steps", "expected"),
    [
        (True, 0, 100, 1.0),
        (True, 10, 100, 0.91),  # 1 - 0.9 * 0.1
        (True, 100, 100, 0.1),
        (True, 11, 250, 0.9604),  # 1 - 0.9 * 0.044
        (False, 10, 100, 0.0),
    ],
)
def test_minigrid_reward(success, steps, max_steps, expected):
    assert minigrid_reward(success, steps, max_steps) == pytest.approx(expected, **EXACT)


def test_minigrid_reward_is_what_the_env_pays():
    # DoorKey-5x5 seed 0: key north of the agent, door at (2, 1), goal at (3, 3); 11 actions.
    env = gym.make("MiniGrid-DoorKey-5x5-v0")
    env.reset(seed=0)
    a = Actions
    for action in (a.right, a.pickup, a.forward, a.forward, a.right, a.toggle, a.forward, a.forward, a.right, a.forward):
        _, reward, terminated, _, _ = env.step(action)
        assert reward == 0 and not terminated
    _, reward, terminated, _, _ = env.step(a.forward)
    assert terminated
    assert reward == pytest.approx(minigrid_reward(True, 11, env.unwrapped.max_steps), **EXACT)


@pytest.mark.parametrize(
    ("success", "t_used", "t_max", "expected"),
    [
        (True, 0, 100, 0.5),
        (True, 50, 100, 0.375),  # 0.5 * (1 - 0.25)
        (True, 100, 100, 0.25),  # timed out on the last step still pays half
        (True, 11, 250, 0.489),  # 0.5 * (1 - 0.022)
        (False, 50, 100, 0.0),
    ],
)
def test_mission_reward(success, t_used, t_max, expected):
    assert mission_reward(success, t_used, t_max) == pytest.approx(expected, **EXACT)


@pytest.mark.parametrize(
    ("i", "n", "t_used", "t_max", "expected"),
    [
        (1, 1, 0, 100, 0.5),  # R_t / 1
        (1, 4, 0, 250, 0.125),  # instant first of four: 0.5 / 4
        (2, 4, 2, 250, 0.124),  # T_2 = 125: 0.5 (1 - 0.5 * 2/125) / 4 = 0.496 / 4
        (3, 4, 6, 250, 0.123),  # T_3 = 187.5: 0.5 (1 - 0.016) / 4
        (4, 4, 11, 250, 0.12225),  # T_4 = 250: 0.5 (1 - 0.022) / 4
        (1, 2, 25, 100, 0.1875),  # T_1 = 50: 0.5 (1 - 0.25) / 2
        (1, 2, 100, 100, 0.0),  # T_used = 2 T_1: the formula itself gives 0
        (1, 2, 101, 100, 0.0),  # past 2 T_1: cut off (the formula would give -0.0025)
        (1, 3, 67, 100, 0.0),  # 2 T_1 = 66.67 < 67: cut off
        (1, 3, 66, 100, 0.005 / 3),  # just inside: 0.5 (1 - 0.99) / 3
        (2, 3, 130, 100, 0.0125 / 3),  # T_2 = 66.67: 0.5 (1 - 0.975) / 3
        (3, 3, 200, 100, 0.0),  # last subgoal: T_3 = T_max, 2 T_3 = 200 -> exactly 0
    ],
)
def test_subgoal_reward(i, n, t_used, t_max, expected):
    assert subgoal_reward(i, n, t_used, t_max) == pytest.approx(expected, **EXACT)


def test_subgoal_reward_is_never_negative():
    for n in range(1, 6):
        for i in range(1, n + 1):
            for t in range(0, 301, 7):
                assert subgoal_reward(i, n, t, 100) >= 0.0


def test_n_changes_as_the_plan_grows():
    # First subgoal done at step 10 of 100 while the plan held 2 items (n = 2); the planner then
    # discovers a locked door and the plan at the second completion is 1 done + 3 remaining (n = 4).
    first = subgoal_reward(1, 2, 10, 100)  # T_1 = 50: 0.5 (1 - 0.1) / 2
    second = subgoal_reward(2, 4, 30, 100)  # T_2 = 50: 0.5 (1 - 0.3) / 4
    assert first == pytest.approx(0.225, **EXACT)
    assert second == pytest.approx(0.0875, **EXACT)


def test_config_weights_scale_the_terms():
    cfg = RewardConfig(mission_weight=1.0, subgoal_weight=0.2)
    assert mission_reward(True, 50, 100, cfg) == pytest.approx(0.75, **EXACT)
    assert subgoal_reward(1, 2, 25, 100, cfg) == pytest.approx(0.2 * 0.75 / 2, **EXACT)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: subgoal_reward(0, 3, 1, 100), "1 <= i <= n"),
        (lambda: subgoal_reward(4, 3, 1, 100), "1 <= i <= n"),
        (lambda: subgoal_reward(1, 3, -1, 100), "T_used"),
        (lambda: mission_reward(True, 1, 0), "T_max"),
        (lambda: minigrid_reward(True, 1, 0), "T_max"),
        (lambda: RewardConfig(mission_weight=-1.0), "must be >= 0"),
        (lambda: reward_mode_for("ppo"), "unknown method"),
    ],
)
def test_bad_arguments_say_what_is_wrong(call, match):
    with pytest.raises(ValueError, match=match):
        call()


@pytest.mark.parametrize(
    ("method", "mode"),
    [("base", "minigrid"), ("reasoning-only", "minigrid"), ("lgrl", "lgrl"), ("no-guidance", "lgrl")],
)
def test_reward_mode_for(method, mode):
    assert reward_mode_for(method) == mode
