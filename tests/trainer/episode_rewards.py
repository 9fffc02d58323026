"""Test helper (tests/trainer): one seeded episode under the LGRL reward, each step's reward kept."""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from lgrl_trainer.grounding.rewards import RewardConfig
from lgrl_trainer.grounding.tracker import SubgoalTracker
from lgrl_trainer.planning.local_planner import LocalPlanner
from lgrl_trainer.runs.episodes import run_episode


def lgrl_episode_rewards(env_id: str, seed: int, agent: Any, reward_cfg: RewardConfig) -> tuple[list[float], SubgoalTracker, Any, Any]:
    """(the reward of each step, the tracker, the env, run_episode's result) of `agent`'s episode
    on `env_id` with seed `seed`, subgoals from the in-process rule planner, full view."""
    env = gym.make(env_id)
    tracker = SubgoalTracker(reward_mode="lgrl", observability="full", env_id=env_id, reward_cfg=reward_cfg)
    rewards: list[float] = []
    step = tracker.step

    def recording(*args):
        st = step(*args)
        rewards.append(st.reward)
        return st

    tracker.step = recording
    result = run_episode(env, seed, agent, tracker, LocalPlanner())
    return rewards, tracker, env, result
