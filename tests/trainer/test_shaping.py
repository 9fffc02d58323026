"""Distance shaping (lgrl_trainer.grounding.shaping): the costs it is built on, and that it is a
potential difference: over an episode its discounted sum is the last state's discounted
potential, 0 for an episode that ended, whatever the agent did."""

from __future__ import annotations

import gymnasium as gym
import minigrid  # noqa: F401  (registers the envs)
import numpy as np
import pytest

from lgrl_shared.grammar import make_subgoal
from lgrl_trainer.grounding.executor import FORWARD, LEFT, RIGHT, ScriptedExecutor, facing_costs, shortest_first_actions
from lgrl_trainer.grounding.rewards import RewardConfig
from lgrl_trainer.grounding.tracker import SubgoalTracker
from lgrl_trainer.rl.config import TrainConfig

from episode_rewards import lgrl_episode_rewards  # tests/trainer helper

EXACT = {"abs": 1e-12}
GAMMA = 0.99
COEF = 0.01


def _successors(u) -> dict[int, tuple[int, int, int]]:
    x, y, d = int(u.agent_pos[0]), int(u.agent_pos[1]), int(u.agent_dir)
    out = {LEFT: (x, y, (d - 1) % 4), RIGHT: (x, y, (d + 1) % 4)}
    fx, fy = int(u.front_pos[0]), int(u.front_pos[1])
    if u.grid.get(fx, fy) is None:
        out[FORWARD] = (fx, fy, d)
    return out


@pytest.mark.parametrize("seed", range(10))
def test_costs_agree_with_the_shortest_first_actions_on_gotoobj(seed: int) -> None:
    """GoToObj has one object and no doors: both searches see the same unit-cost grid, so the
    actions that lower the cost by one are the ones that begin a shortest way."""
    env = gym.make("BabyAI-GoToObj-v0")
    env.reset(seed=seed)
    u = env.unwrapped
    obj = next(o for o in u.grid.grid if o is not None and o.type not in ("wall", "door"))
    ref = make_subgoal("go_to", obj.type, obj.color).object
    costs = facing_costs(env, ref)
    now = costs[(int(u.agent_pos[0]), int(u.agent_pos[1]), int(u.agent_dir))]
    expected = shortest_first_actions(env, ref)
    if now == 0:
        assert expected is None  # facing it already
        return
    lower = {a for a, s in _successors(u).items() if costs[s] == now - 1}
    assert lower == expected


def test_costs_count_turns_and_steps_and_are_none_without_the_object() -> None:
    env = gym.make("BabyAI-GoToObj-v0")
    env.reset(seed=3)
    u = env.unwrapped
    obj = next(o for o in u.grid.grid if o is not None and o.type not in ("wall", "door"))
    ref = make_subgoal("go_to", obj.type, obj.color).object
    costs = facing_costs(env, ref)
    ox, oy = obj.cur_pos
    # west of the object facing east: 0; facing north there: one right turn; one more cell west: 1 step
    if u.grid.get(ox - 2, oy) is None and u.grid.get(ox - 1, oy) is None:
        assert costs[(ox - 1, oy, 0)] == 0
        assert costs[(ox - 1, oy, 3)] == 1
        assert costs[(ox - 2, oy, 0)] == 1
        assert costs[(ox - 1, oy, 2)] == 2
    other = "red" if obj.color != "red" else "blue"
    assert facing_costs(env, make_subgoal("go_to", obj.type, other).object) is None


class _Random:
    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def reset(self, env, obs) -> None:
        pass

    def act(self, env, obs, subgoal, plan) -> int:
        return int(self.rng.integers(0, 6))  # every action but `done`


def _rewards(env_id: str, seed: int, agent_factory, shaping: float) -> tuple[list[float], SubgoalTracker, object]:
    rewards, tracker, env, result = lgrl_episode_rewards(env_id, seed, agent_factory(),
                                                         RewardConfig(distance_shaping=shaping, gamma=GAMMA))
    return rewards, tracker, (env, result)


ENVS = ["BabyAI-GoToObj-v0", "MiniGrid-KeyCorridorS3R1-v0", "MiniGrid-UnlockPickup-v0", "MiniGrid-DoorKey-5x5-v0"]


@pytest.mark.parametrize("env_id", ENVS)
def test_shaping_sums_to_zero_over_an_episode_that_ends(env_id: str) -> None:
    """The scripted executor walks shortest ways and ends each episode: the shaped rewards minus
    the paper's are F_t, whose discounted sum telescopes to 0, subgoal changes included."""
    for seed in range(3):
        plain, _, _ = _rewards(env_id, seed, lambda: ScriptedExecutor("full"), 0.0)
        shaped, _, (_, result) = _rewards(env_id, seed, lambda: ScriptedExecutor("full"), COEF)
        assert result.success and len(plain) == len(shaped)
        f = np.array(shaped) - np.array(plain)
        assert np.any(f != 0)
        assert float(np.sum(f * GAMMA ** np.arange(len(f)))) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("env_id", ENVS)
def test_shaping_of_a_cut_off_episode_is_the_last_potential(env_id: str) -> None:
    """A random walk runs into the time limit: the sum is gamma^T Phi(s_T, g_T), which the value
    bootstrapped there stands for."""
    for seed in range(5):
        plain, _, _ = _rewards(env_id, seed, lambda: _Random(seed), 0.0)
        shaped, tracker, (env, result) = _rewards(env_id, seed, lambda: _Random(seed), COEF)
        if result.success:
            continue  # a lucky walk: it ended, and the test above covers that
        assert result.steps == env.unwrapped.max_steps
        f = np.array(shaped) - np.array(plain)
        last = tracker._shaping.potential(env)
        assert last != 0.0 or tracker.subgoal is None
        assert float(np.sum(f * GAMMA ** np.arange(len(f)))) == pytest.approx(GAMMA ** len(f) * last, abs=1e-9)
        return
    pytest.fail("every random walk succeeded")


def test_one_step_towards_the_object_pays_its_progress() -> None:
    env = gym.make("BabyAI-GoToObj-v0")
    for seed in range(20):
        obs, _ = env.reset(seed=seed)
        u = env.unwrapped
        obj = next(o for o in u.grid.grid if o is not None and o.type not in ("wall", "door"))
        sg = make_subgoal("go_to", obj.type, obj.color)
        costs = facing_costs(env, sg.object)
        k = costs[(int(u.agent_pos[0]), int(u.agent_pos[1]), int(u.agent_dir))]
        actions = shortest_first_actions(env, sg.object)
        if not actions or FORWARD not in actions or k < 2:
            continue
        tracker = SubgoalTracker(reward_mode="lgrl", env_id="BabyAI-GoToObj-v0",
                                 reward_cfg=RewardConfig(distance_shaping=COEF, gamma=GAMMA))
        tracker.reset(env, obs)
        tracker.set_plan(sg)
        first = tracker.step(env, *env.step(FORWARD)[:4]).reward  # carries Phi(s_0) - 0 = -c k
        obs, r, term, trunc, _ = env.step(LEFT)
        second = tracker.step(env, obs, r, term, trunc).reward
        assert first == pytest.approx(GAMMA * -COEF * (k - 1) - (-COEF * k) + (-COEF * k), **EXACT)
        k2 = facing_costs(env, sg.object)[(int(u.agent_pos[0]), int(u.agent_pos[1]), int(u.agent_dir))]
        assert second == pytest.approx(GAMMA * -COEF * k2 - (-COEF * (k - 1)), **EXACT)
        return
    pytest.fail("no seed starts two or more actions away with a step forward on a shortest way")


def test_shaping_is_refused_for_the_minigrid_reward_and_below_zero() -> None:
    with pytest.raises(ValueError, match="methods lgrl and no-guidance only; got 0.01 with method base"):
        TrainConfig(method="base", distance_shaping=0.01)
    with pytest.raises(ValueError, match="must be >= 0"):
        TrainConfig(method="lgrl", distance_shaping=-0.1)
    assert TrainConfig(method="no-guidance", distance_shaping=0.01).distance_shaping == 0.01
