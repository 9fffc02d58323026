"""The no-op penalty (lgrl_trainer.grounding.noop): exactly -cost for an action that changes
nothing, 0 for any other, on real Minigrid envs; and only in the LGRL reward."""

from __future__ import annotations

import gymnasium as gym
import minigrid  # noqa: F401  (registers the envs)
import numpy as np
import pytest
from minigrid.core.actions import Actions
from minigrid.core.world_object import Ball, Box, Key

from lgrl_trainer.grounding.noop import NoopPenalty
from lgrl_trainer.grounding.rewards import RewardConfig
from lgrl_trainer.rl.config import TrainConfig

from episode_rewards import lgrl_episode_rewards  # tests/trainer helper

COST = 0.01


def _empty_room(seed: int = 0):
    """Empty-6x6: the agent at (1, 1) facing east, walls around a 4x4 floor."""
    env = gym.make("MiniGrid-Empty-6x6-v0")
    env.reset(seed=seed)
    return env, env.unwrapped


def _act(env, penalty: NoopPenalty, action: Actions) -> float:
    _, _, terminated, _, _ = env.step(action)
    return penalty.step(env, terminated)


def test_forward_into_a_wall_costs_a_turn_does_not() -> None:
    env, u = _empty_room()
    u.agent_pos, u.agent_dir = np.array((1, 1)), 3  # facing north, the wall ahead
    penalty = NoopPenalty(COST)
    penalty.reset(env)
    assert _act(env, penalty, Actions.forward) == -COST
    assert _act(env, penalty, Actions.forward) == -COST
    assert _act(env, penalty, Actions.right) == 0.0  # now facing east, the floor ahead
    assert _act(env, penalty, Actions.forward) == 0.0


@pytest.mark.parametrize("make, toggle_cost", [(lambda: Ball("red"), -COST), (lambda: Key("red"), -COST),
                                                (lambda: Box("red"), 0.0)])
def test_toggle_facing_an_object_costs_unless_it_changes_the_world(make, toggle_cost: float) -> None:
    """A ball or key ignores `toggle`; a box opens, and Minigrid takes it out of the world: a
    change, which the penalty does not price (it only prices nothing happening)."""
    env, u = _empty_room()
    u.agent_pos, u.agent_dir = np.array((1, 1)), 0
    u.grid.set(2, 1, make())
    penalty = NoopPenalty(COST)
    penalty.reset(env)
    assert _act(env, penalty, Actions.toggle) == toggle_cost
    assert _act(env, penalty, Actions.drop) == -COST  # carrying nothing
    if toggle_cost:
        assert _act(env, penalty, Actions.pickup) == 0.0  # picked up: the agent's hands changed
        assert _act(env, penalty, Actions.pickup) == -COST  # hands full, the cell ahead empty


def test_a_step_that_ends_the_episode_is_never_a_noop() -> None:
    env, u = _empty_room()
    penalty = NoopPenalty(COST)
    penalty.reset(env)
    env.step(Actions.left)
    assert penalty.step(env, terminated=True) == 0.0


def test_negative_costs_are_refused() -> None:
    with pytest.raises(ValueError, match="no-op penalty must be >= 0"):
        NoopPenalty(-0.1)
    with pytest.raises(ValueError, match="no-op penalty -0.1"):
        RewardConfig(noop_penalty=-0.1)
    with pytest.raises(ValueError, match="--noop-penalty .* methods lgrl and no-guidance only; got 0.01 with method base"):
        TrainConfig(method="base", noop_penalty=0.01)
    assert TrainConfig(method="no-guidance", noop_penalty=0.01).noop_penalty == 0.01


class _RandomRecording:
    """Random actions; keeps each action with whether the agent faced a wall when taking it."""

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.taken: list[tuple[int, bool]] = []

    def reset(self, env, obs) -> None:
        self.taken = []

    def act(self, env, obs, subgoal, plan) -> int:
        u = env.unwrapped
        front = u.grid.get(*u.front_pos)
        action = int(self.rng.integers(0, 7))
        self.taken.append((action, front is not None and front.type == "wall"))
        return action


def _episode_rewards(env_id: str, seed: int, cost: float) -> tuple[list[float], list[tuple[int, bool]]]:
    agent = _RandomRecording(seed)
    rewards, *_ = lgrl_episode_rewards(env_id, seed, agent, RewardConfig(noop_penalty=cost))
    return rewards, agent.taken


@pytest.mark.parametrize("env_id", ["BabyAI-GoToObj-v0", "MiniGrid-KeyCorridorS3R1-v0", "MiniGrid-UnlockPickup-v0"])
def test_the_tracker_adds_exactly_the_penalty_to_the_lgrl_reward(env_id: str) -> None:
    """The same seeded episode with and without the penalty: the rewards differ by -cost or 0 at
    each step; every step into a wall costs it, no turn does."""
    plain, taken = _episode_rewards(env_id, 3, 0.0)
    priced, taken_again = _episode_rewards(env_id, 3, COST)
    assert taken == taken_again and len(plain) == len(priced) == len(taken)
    diffs = [p - q for p, q in zip(priced, plain)]
    assert all(d == pytest.approx(0.0, abs=1e-12) or d == pytest.approx(-COST, abs=1e-12) for d in diffs)
    charged = [d < -COST / 2 for d in diffs]
    for (action, wall_ahead), paid in zip(taken, charged):
        if action == Actions.forward and wall_ahead:
            assert paid
        if action in (Actions.left, Actions.right):
            assert not paid
    assert any(charged)
