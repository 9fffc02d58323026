"""The up-front mission check of `train` and `eval`: every env's missions must be ones the planner
reads (lgrl_shared.missions), or the command refuses the env before its first step.

An env draws its mission at reset, so a few seeded resets are read; the forms an env draws from
are few and fixed (Minigrid's and BabyAI's mission generators), and a form the sample misses is
still refused later, per episode, by the planner's 422 (the tracker then stops asking).
"""

from __future__ import annotations

from collections.abc import Iterable

import gymnasium as gym
import minigrid  # noqa: F401  (registers the MiniGrid and BabyAI envs)

from lgrl_shared.missions import UnsupportedMission, parse_mission

CHECK_SEEDS = 8


class MissionRefused(ValueError):
    """An env whose missions the planner cannot read; the message is the one line to print."""


def mission_supported(mission: str) -> bool:
    try:
        parse_mission(mission)
    except UnsupportedMission:
        return False
    return True


def sample_missions(env_id: str, seeds: int = CHECK_SEEDS) -> list[str]:
    """The distinct missions of `env_id` over resets with seeds 0..seeds-1."""
    env = gym.make(env_id)
    try:
        found: list[str] = []
        for seed in range(seeds):
            env.reset(seed=seed)
            mission = str(env.unwrapped.mission)
            if mission not in found:
                found.append(mission)
        return found
    finally:
        env.close()


def check_missions(env_ids: Iterable[str], seeds: int = CHECK_SEEDS) -> None:
    """Raise MissionRefused naming the first env with a mission the planner cannot read."""
    for env_id in env_ids:
        for mission in sample_missions(env_id, seeds):
            try:
                parse_mission(mission)
            except UnsupportedMission as exc:
                raise MissionRefused(f"{env_id}: the planner cannot plan its mission {mission!r}: {exc.reason}") from None
