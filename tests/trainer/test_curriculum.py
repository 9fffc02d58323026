"""Curriculum promotion on a rolling success rate, short env names, and mixed-task slot weights."""

from __future__ import annotations

from collections import Counter

import gymnasium as gym
import minigrid  # noqa: F401
import pytest

from lgrl_trainer.rl.config import ENV_ALIASES, TrainConfig, resolve_env_id
from lgrl_trainer.rl.vec_env import Episode, assign_env_ids
from lgrl_trainer.runs.curriculum import DEFICIT_FLOOR, MIN_EPISODES_TO_WEIGH, REWEIGH_EVERY_UPDATES, Curriculum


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


def test_the_last_stage_finishes_at_its_own_threshold() -> None:
    cur = Curriculum(["GoToDoor", "GoToObject"], threshold=0.5, window=4, final_threshold=1.0)
    assert cur.record(_eps(cur.env_id, [True, True, False, False]))  # 0.5 promotes the first stage
    cur.record(_eps(cur.env_id, [True, True, True, False]))
    assert not cur.finished  # 0.75 is past the promotion threshold, short of the final one
    cur.record(_eps(cur.env_id, [True] * 3))
    assert not cur.finished  # the failure is still in the window of 4
    cur.record(_eps(cur.env_id, [True]))
    assert cur.finished and cur.stage == 1
    assert Curriculum(["GoToDoor"], threshold=0.8).final_threshold == 0.8
    with pytest.raises(ValueError, match="threshold"):
        Curriculum(["GoToDoor"], final_threshold=1.5)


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


def test_deficit_weights_are_the_distance_below_the_threshold_with_a_floor() -> None:
    stages = ["GoToDoor", "GoToObject", "KeyCorridorS3R1", "KeyCorridorS3R2", "KeyCorridorS3R3"]
    cur = Curriculum(stages, threshold=0.95, window=1, stage=4)
    door, obj, r1, r2 = (resolve_env_id(s) for s in stages[:4])
    weights = cur.deficit_weights({door: 0.99, obj: 0.6, r1: 1.0, r2: 0.9, cur.env_id: 0.5})
    assert weights == pytest.approx({door: DEFICIT_FLOOR, obj: 0.35, r1: DEFICIT_FLOOR, r2: 0.05})
    # 16 rehearsal slots of 64 in proportion to 0.02 : 0.35 : 0.02 : 0.05: exact shares 0.727,
    # 12.727, 0.727, 1.818 and 48 for the stage itself; floors 0, 12, 0, 1, 48, each stage at least
    # one (63 slots), and the last slot to the largest remainder (S3R2's 0.818).
    counts = Counter(cur.slot_env_ids(64, 0.25, weights))
    assert counts == {door: 1, obj: 12, r1: 1, r2: 2, cur.env_id: 48}


def test_deficit_weights_of_stages_without_a_rate_are_even() -> None:
    cur = Curriculum(["GoToDoor", "GoToObject", "KeyCorridorS3R1"], threshold=0.9, stage=2)
    weights = cur.deficit_weights({})  # a resumed run: every window empty
    assert weights == {resolve_env_id("GoToDoor"): 0.9, resolve_env_id("GoToObject"): 0.9}
    assert cur.slot_env_ids(64, 0.25, weights) == cur.slot_env_ids(64, 0.25)


@pytest.mark.parametrize("share,weighting,message", [
    (0.25, "by-need", "weighting must be one of even, deficit"),
    (0.0, "deficit", "needs a --curriculum-rehearsal share above 0"),
])
def test_bad_rehearsal_weightings_are_rejected(share: float, weighting: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        TrainConfig(curriculum=["GoToDoor", "GoToObject"], curriculum_rehearsal=share, curriculum_rehearsal_weighting=weighting)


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


def test_the_trainer_reweighs_deficit_rehearsal_every_fifty_updates(tmp_path) -> None:
    from lgrl_trainer.runs import train

    stages = ["GoToDoor", "GoToObject", "KeyCorridorS3R1"]
    cfg = TrainConfig(curriculum=stages, curriculum_threshold=0.9, curriculum_rehearsal=0.5,
                      curriculum_rehearsal_weighting="deficit", num_envs=8, rollout_len=32, run_dir=str(tmp_path / "run"))
    (tmp_path / "run").mkdir()
    trainer = train.Trainer(cfg, "run-test", resume=False, tensorboard=False, progress=False)
    try:
        trainer.curriculum.stage = 2
        door, obj, r1 = (resolve_env_id(s) for s in stages)
        even = trainer.slot_env_ids()  # no window holds enough episodes yet: 2 and 2
        assert Counter(even) == {door: 2, obj: 2, r1: 4}
        trainer.recent_by_env[door].extend(_eps(door, [True] * MIN_EPISODES_TO_WEIGH))
        trainer.recent_by_env[obj].extend(_eps(obj, [False] * MIN_EPISODES_TO_WEIGH))
        trainer.state.update = REWEIGH_EVERY_UPDATES - 1
        assert trainer._reweigh(even) is even  # not due yet
        trainer.state.update = REWEIGH_EVERY_UPDATES
        # weights 0.02 : 0.9 for 4 slots: GoToDoor keeps its one, GoToObject takes the other three
        assert Counter(trainer._reweigh(even)) == {door: 1, obj: 3, r1: 4}
    finally:
        trainer.runlog.close()


def test_rehearsal_opens_once_the_stage_reaches_its_rate(tmp_path) -> None:
    from lgrl_trainer.runs import train

    stages = ["GoToDoor", "GoToObject", "KeyCorridorS3R1"]
    cfg = TrainConfig(curriculum=stages, curriculum_threshold=0.9, curriculum_rehearsal=0.5, curriculum_rehearsal_after=0.2,
                      num_envs=8, rollout_len=32, run_dir=str(tmp_path / "run"))
    (tmp_path / "run").mkdir()
    trainer = train.Trainer(cfg, "run-test", resume=False, tensorboard=False, progress=False)
    try:
        cur = trainer.curriculum
        door, obj, r1 = (resolve_env_id(s) for s in stages)
        cur.stage = 2  # just promoted to S3R1: its window is empty
        closed = trainer.slot_env_ids()
        assert Counter(closed) == {r1: 8}
        # 0.18 over 50 episodes: still closed, on any update
        cur.record(_eps(r1, [True] * 9 + [False] * 41))
        assert trainer._reweigh(closed) is closed
        cur.record(_eps(r1, [True] * 3))  # 12 of 53 = 0.226
        opened = trainer._reweigh(closed)
        assert Counter(opened) == {door: 2, obj: 2, r1: 4}
        # It stays open for the stage when the rate dips again.
        cur.record(_eps(r1, [False] * 100))
        assert Counter(trainer.slot_env_ids()) == {door: 2, obj: 2, r1: 4}
        assert trainer._reweigh(opened) is opened
    finally:
        trainer.runlog.close()


def test_rehearsal_opens_after_its_wait_below_the_rate(tmp_path) -> None:
    from lgrl_trainer.runs import train

    stages = ["GoToDoor", "GoToObject", "KeyCorridorS3R1"]
    cfg = TrainConfig(curriculum=stages, curriculum_threshold=0.9, curriculum_rehearsal=0.5, curriculum_rehearsal_after=0.5,
                      curriculum_rehearsal_after_frames=10_000, num_envs=8, rollout_len=32, run_dir=str(tmp_path / "run"))
    (tmp_path / "run").mkdir()
    trainer = train.Trainer(cfg, "run-test", resume=False, tensorboard=False, progress=False)
    try:
        cur = trainer.curriculum
        door, obj, r1 = (resolve_env_id(s) for s in stages)
        cur.stage, cur.stage_start_frames = 2, 40_000
        cur.record(_eps(r1, [False] * 60))  # pays nothing
        trainer.state.frames = 49_999  # 9,999 frames into the stage: still closed
        closed = trainer.slot_env_ids()
        assert Counter(closed) == {r1: 8} and trainer._reweigh(closed) is closed
        trainer.state.frames = 50_000
        opened = trainer._reweigh(closed)
        assert Counter(opened) == {door: 2, obj: 2, r1: 4}
        assert trainer._rehearsal_open_stage == 2  # and it stays open (the checkpoint keeps it)
    finally:
        trainer.runlog.close()


@pytest.mark.parametrize("frames, after", [(-1, 0.5), (10_000, 0.0)])
def test_bad_rehearsal_after_frames_is_rejected(frames: int, after: float) -> None:
    with pytest.raises(ValueError, match="--curriculum-rehearsal-after-frames"):
        TrainConfig(curriculum=["GoToDoor", "GoToObject"], curriculum_rehearsal=0.25, curriculum_rehearsal_after=after,
                    curriculum_rehearsal_after_frames=frames)


def test_too_few_episodes_keep_rehearsal_closed() -> None:
    cur = Curriculum(["GoToDoor", "GoToObject"], window=200, stage=1)
    cur.record(_eps(cur.env_id, [True] * (MIN_EPISODES_TO_WEIGH - 1)))
    assert not cur.reached(0.2)
    cur.record(_eps(cur.env_id, [True]))
    assert cur.reached(0.2) and cur.reached(1.0)


@pytest.mark.parametrize("after, share", [(-0.1, 0.25), (1.5, 0.25), (0.2, 0.0)])
def test_bad_rehearsal_after_is_rejected(after: float, share: float) -> None:
    with pytest.raises(ValueError, match="--curriculum-rehearsal-after"):
        TrainConfig(curriculum=["GoToDoor", "GoToObject"], curriculum_rehearsal=share, curriculum_rehearsal_after=after)
