"""The two reward schemes: Minigrid's own and LGRL's mission + subgoal terms.

Minigrid (methods `base`, `reasoning-only`): 1 - 0.9 T_used/T_max on success, else 0; the env
already pays it, `minigrid_reward` states it for tests and documentation.

LGRL (methods `lgrl`, `no-guidance`; paper, R_m = R_t = 0.5):
    mission     r_m = R_m (1 - 0.5 T_used/T_max) on success, else 0
    subgoal i   r_i = R_t (1 - 0.5 T_used/T_i), T_i = (i/n) T_max, r_i = 0 if T_used > 2 T_i
    total       r = r_m + (1/n) sum_i r_i, each share r_i / n paid on the step subgoal i completes
T_used is the number of env steps since the episode began (Minigrid's step_count) at the step
that pays, as in the paper: a subgoal's budget T_i is measured from the episode start, not from
the previous subgoal. The factor 0.5 makes T_used = 2 T_i give exactly 0 already; the cut-off
only stops the term going negative past that budget.

n is not known in advance (the planner is asked one subgoal at a time): the caller passes the
plan length as it stands when subgoal i completes, i - 1 completed before it plus the remaining
plan that still starts with subgoal i. With a planner that always returns a one-item plan,
n = i for every subgoal.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

RewardMode = Literal["minigrid", "lgrl"]
REWARD_MODES: tuple[str, ...] = ("minigrid", "lgrl")

# Which reward each of DESIGN.md's four methods trains with.
METHOD_REWARD_MODE: dict[str, RewardMode] = {
    "base": "minigrid",
    "reasoning-only": "minigrid",
    "lgrl": "lgrl",
    "no-guidance": "lgrl",
}


@dataclass(frozen=True)
class RewardConfig:
    """Weights of the LGRL reward."""

    mission_weight: float = 0.5
    """R_m: the mission term's value for an instant success."""
    subgoal_weight: float = 0.5
    """R_t: each subgoal term's value for an instant completion, before the 1/n share."""
    distance_shaping: float = 0.0
    """coef of the potential-based term for each action's progress towards the subgoal's object
    (lgrl_trainer.grounding.shaping); 0, the paper's reward, leaves it out."""
    gamma: float = 0.99
    """the discount the shaping term is built for: the PPO gamma of the run."""
    noop_penalty: float = 0.0
    """cost of an action that changes nothing (lgrl_trainer.grounding.noop); 0, the paper's
    reward, leaves it out."""

    def __post_init__(self) -> None:
        if min(self.mission_weight, self.subgoal_weight, self.distance_shaping, self.noop_penalty) < 0:
            raise ValueError(
                f"reward weights must be >= 0, got R_m={self.mission_weight}, R_t={self.subgoal_weight}, "
                f"distance shaping {self.distance_shaping}, no-op penalty {self.noop_penalty}"
            )


def _check_steps(t_used: int, t_max: int) -> None:
    if t_max <= 0:
        raise ValueError(f"T_max must be > 0, got {t_max}")
    if t_used < 0:
        raise ValueError(f"T_used must be >= 0, got {t_used}")


def minigrid_reward(success: bool, steps: int, max_steps: int) -> float:
    """Minigrid's reward: 1 - 0.9 steps/max_steps on success, else 0."""
    _check_steps(steps, max_steps)
    return 1.0 - 0.9 * (steps / max_steps) if success else 0.0


def mission_reward(success: bool, t_used: int, t_max: int, cfg: RewardConfig = RewardConfig()) -> float:
    """r_m = R_m (1 - 0.5 T_used/T_max) on success, else 0."""
    _check_steps(t_used, t_max)
    return cfg.mission_weight * (1.0 - 0.5 * t_used / t_max) if success else 0.0


def subgoal_reward(i: int, n: int, t_used: int, t_max: int, cfg: RewardConfig = RewardConfig()) -> float:
    """The share r_i / n paid on the step subgoal i (1-based) of a plan of n completes.

    T_i = (i/n) T_max, so T_used/T_i = T_used n / (i T_max); the cut-off T_used > 2 T_i is
    tested in integers, so it is exact at the boundary.
    """
    if not 1 <= i <= n:
        raise ValueError(f"subgoal index must satisfy 1 <= i <= n, got i={i}, n={n}")
    _check_steps(t_used, t_max)
    if t_used * n > 2 * i * t_max:
        return 0.0
    r_i = cfg.subgoal_weight * (1.0 - 0.5 * (t_used * n) / (i * t_max))
    return r_i / n


def reward_mode_for(method: str) -> RewardMode:
    """The reward scheme of a method name (base, reasoning-only, lgrl, no-guidance)."""
    try:
        return METHOD_REWARD_MODE[method]
    except KeyError:
        raise ValueError(f"unknown method {method!r}; use one of {', '.join(METHOD_REWARD_MODE)}") from None
