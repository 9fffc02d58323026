"""Curriculum promotion on a rolling success rate, short env names, and mixed-task slot weights."""

from __future__ import annotations

from collections import Counter

import gymnasium as gym
import minigrid  # noqa: F401
import pytest

from lgrl_trainer.rl.config import ENV_ALIASES, resolve_env_id
from lgrl_trainer.rl.vec_env import Episode, assign_env_ids
from lgrl_trainer.runs.curriculum import Curriculum


def _eps(env_id: str, successes: list[bool]) -> list[Episode]:
    return [Episode(env_id, 1.0 if s else 0.0, 10, s, 0) for s in successes]


def test_promotion_is_exact_at_the_threshold_and_ignores_other_envs() -> None:
    cur = Curriculum(["GoToDoor", "GoToObject"], threshold=0.75, window=4)
    assert not cur.record(_eps(cur.env_id, [True, False, True]))
    assert not cur.record(_eps("MiniGrid-GoToObject-6x6-N2-v0", [True] * 10))  # not this stage's env
    assert cur.stage == 0
    assert cur.record(_eps(cur.env_id, [True]))  # 3/4 >= 0.75
    assert cur.stage == 1 and cur.env_id == "MiniGrid-GoToObject-6x6-N2-v0" and cur.success_rate == 0.0
    assert not cur.finished
    cur.record(_eps(cur.env_id, [True] * 4))
    assert cur.stage == 1 and cur.finished  # the last stage never promotes past the end


def test_rolling_window_forgets_old_episodes() -> None:
    cur = Curriculum(["GoToDoor", "GoToObject"], threshold=1.0, window=3)
    cur.record(_eps(cur.env_id, [False, True, True]))
    assert cur.stage == 0
    assert cur.record(_eps(cur.env_id, [True]))  # the failure fell out of the window


@pytest.mark.parametrize("name", sorted(ENV_ALIASES))
def test_every_short_name_is_a_registered_env(name: str) -> None:
    env = gym.make(resolve_env_id(name))
    obs, _ = env.reset(seed=0)
    assert obs["image"].shape == (7, 7, 3)
    env.close()


@pytest.mark.parametrize(
    "weights,num_envs,expected",
    [([1, 3], 16, {"A": 4, "B": 12}), ([1, 1], 5, {"A": 3, "B": 2}), ([1, 100], 8, {"A": 1, "B": 7}), ([], 4, {"A": 2, "B": 2})],
)
def test_slots_follow_the_weights(weights: list[float], num_envs: int, expected: dict[str, int]) -> None:
    slots = assign_env_ids(["A", "B"], weights, num_envs)
    assert len(slots) == num_envs and Counter(slots) == expected


def test_slots_are_interleaved() -> None:
    slots = assign_env_ids(["A", "B"], [1, 3], 8)
    assert slots[:4].count("A") == 1  # every prefix has about the mix


def test_bad_weights_are_rejected() -> None:
    with pytest.raises(ValueError, match="> 0"):
        assign_env_ids(["A", "B"], [1, 0], 4)
    with pytest.raises(ValueError, match="slots"):
        assign_env_ids(["A", "B", "C"], [], 2)


def test_stage_budget_promotes_below_the_threshold_and_never_leaves_the_last_stage() -> None:
    cur = Curriculum(["GoToDoor", "GoToObject", "KeyCorridorS3R1"], threshold=0.9, window=4, stage_frames=1000)
    assert not cur.record(_eps(cur.env_id, [False] * 4), frames=999)
    assert cur.record(_eps(cur.env_id, [False]), frames=1000)  # exactly the budget
    assert cur.stage == 1 and cur.stage_start_frames == 1000 and cur.promoted_by == "frames"
    assert not cur.record(_eps(cur.env_id, [False]), frames=1998)
    assert cur.record(_eps(cur.env_id, [True] * 4), frames=1999)  # 4/4 before the budget
    assert cur.stage == 2 and cur.promoted_by == "threshold" and cur.stage_start_frames == 1999
    assert not cur.record(_eps(cur.env_id, [False]), frames=10**9)  # the last stage is never left
    assert cur.stage == 2 and not cur.finished


def test_stage_budget_counts_from_the_stage_start_after_a_resume() -> None:
    cur = Curriculum(["GoToDoor", "GoToObject"], window=4, stage=0, stage_frames=1000, stage_start_frames=5000)
    assert not cur.record(_eps(cur.env_id, [False]), frames=5999)
    assert cur.record(_eps(cur.env_id, [False]), frames=6000)


def test_no_stage_budget_by_default() -> None:
    cur = Curriculum(["GoToDoor", "GoToObject"], window=4)
    assert not cur.record(_eps(cur.env_id, [False] * 4), frames=10**9)
    with pytest.raises(ValueError, match="stage frames"):
        Curriculum(["GoToDoor"], stage_frames=-1)


def test_rehearsal_spreads_its_share_over_the_stages_already_left() -> None:
    stages = ["GoToDoor", "GoToObject", "KeyCorridorS3R1"]
    cur = Curriculum(stages, threshold=1.0, window=2)
    assert cur.slot_env_ids(64, rehearsal=0.25) == [cur.env_id] * 64  # nothing left yet
    cur.record(_eps(cur.env_id, [True, True]))
    assert Counter(cur.slot_env_ids(64, 0.25)) == {resolve_env_id("GoToDoor"): 16, resolve_env_id("GoToObject"): 48}
    cur.record(_eps(cur.env_id, [True, True]))
    counts = Counter(cur.slot_env_ids(64, 0.25))
    assert counts == {resolve_env_id("GoToDoor"): 8, resolve_env_id("GoToObject"): 8, resolve_env_id("KeyCorridorS3R1"): 48}
    assert cur.slot_env_ids(64, 0.0) == [resolve_env_id("KeyCorridorS3R1")] * 64


def test_rehearsal_episodes_never_promote_a_stage() -> None:
    cur = Curriculum(["GoToDoor", "GoToObject", "KeyCorridorS3R1"], threshold=0.5, window=2)
    cur.record(_eps(cur.env_id, [True, True]))
    assert cur.stage == 1
    assert not cur.record(_eps(resolve_env_id("GoToDoor"), [True] * 10))  # a rehearsal slot's successes
    assert cur.stage == 1 and cur.success_rate == 0.0


@pytest.mark.parametrize("share", [-0.1, 1.0, 1.5])
def test_bad_rehearsal_shares_are_rejected(share: float) -> None:
    cur = Curriculum(["GoToDoor", "GoToObject"])
    with pytest.raises(ValueError, match="rehearsal share"):
        cur.slot_env_ids(8, share)
