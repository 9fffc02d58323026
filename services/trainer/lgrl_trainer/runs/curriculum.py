"""The curriculum: stages of env ids, promoted on a rolling success rate (paper section 4:
GoToDoor -> GoToObject -> KeyCorridorS3R1 -> S3R2 -> S3R3 -> larger), or, with a stage budget,
once a stage has had that many frames: a stage the agent cannot pass would otherwise spend the
whole budget and leave the later stages, the ones evaluated, untrained.

Short names map to gymnasium ids through `lgrl_trainer.rl.config.ENV_ALIASES`:
GoToDoor = MiniGrid-GoToDoor-5x5-v0, GoToObject = MiniGrid-GoToObject-6x6-N2-v0,
KeyCorridorS3R1..S6R3 = MiniGrid-KeyCorridorS{n}R{m}-v0, UnlockPickup = MiniGrid-UnlockPickup-v0,
GoToObj = BabyAI-GoToObj-v0, DoorKey5x5 = MiniGrid-DoorKey-5x5-v0. Full ids pass through.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Mapping

from lgrl_trainer.rl.config import check_curriculum_numbers, check_rehearsal, resolve_env_id
from lgrl_trainer.rl.vec_env import Episode, assign_env_ids


DEFICIT_FLOOR = 0.02
"""the smallest rehearsal weight of a stage under the "deficit" weighting (a stage at or above the threshold)."""
# How often the trainer weighs the slots again under the deficit weighting (50 updates are 102,400
# frames at the default 64 x 32; each change cuts every slot's episode, so not much more often),
# and how many episodes an env's window needs before its rate counts.
REWEIGH_EVERY_UPDATES = 50
MIN_EPISODES_TO_WEIGH = 50


class Curriculum:
    def __init__(
        self, stages: list[str], threshold: float = 0.9, window: int = 200, stage: int = 0,
        stage_frames: int = 0, stage_start_frames: int = 0, final_threshold: float | None = None,
        results: Iterable[bool] = (),
    ) -> None:
        """`results`: the current stage's window so far, oldest first (a resumed run's)."""
        if not stages:
            raise ValueError("a curriculum needs at least one stage")
        check_curriculum_numbers(threshold, window, stage_frames)
        if not 0 <= stage < len(stages):
            raise ValueError(f"stage {stage} is outside the curriculum's {len(stages)} stages")
        self.stages = [resolve_env_id(s) for s in stages]
        self.threshold = threshold
        self.final_threshold = threshold if final_threshold is None else final_threshold
        """the rolling success on the last stage that finishes the curriculum."""
        if final_threshold is not None:
            check_curriculum_numbers(final_threshold, window, stage_frames)
        self.window = window
        self.stage = stage
        self.stage_frames = stage_frames
        self.stage_start_frames = stage_start_frames
        """the run's frame count when the current stage began."""
        self.promoted_by: str | None = None
        """why the last promotion happened: "threshold" or "frames"."""
        self._results: deque[bool] = deque((bool(r) for r in results), maxlen=window)

    @property
    def env_id(self) -> str:
        return self.stages[self.stage]

    def slot_env_ids(self, num_envs: int, rehearsal: float = 0.0, stage_weights: Mapping[str, float] | None = None) -> list[str]:
        """Env id of every vector slot: the current stage, and with `rehearsal` that share of the
        slots over the stages already left (each of them at least one slot): evenly, or in
        proportion to `stage_weights` (env id -> weight > 0; see `deficit_weights`).

        Only the current stage's episodes count towards promotion (`record`), so rehearsal never
        promotes or holds back a stage; it keeps the earlier stages' skills in the gradient.
        """
        check_rehearsal(rehearsal, len(self.stages))
        if rehearsal == 0.0 or self.stage == 0:
            return [self.env_id] * num_envs
        earlier = self.stages[: self.stage]
        w = [stage_weights[e] for e in earlier] if stage_weights is not None else [1.0] * len(earlier)
        weights = [rehearsal * x / sum(w) for x in w] + [1.0 - rehearsal]
        return assign_env_ids(earlier + [self.env_id], weights, num_envs)

    def deficit_weights(self, success: Mapping[str, float | None]) -> dict[str, float]:
        """Rehearsal weight of each stage already left: how far its rolling success (`success`,
        env id -> rate, None while too few episodes) is below the threshold, and at least
        DEFICIT_FLOOR, so a stage that is kept still keeps its slot and a stage that slips gets
        the slots back. A stage with no rate yet weighs as one never passed."""
        return {e: max(DEFICIT_FLOOR, self.threshold - (success.get(e) or 0.0)) for e in self.stages[: self.stage]}

    def reached(self, rate: float, min_episodes: int = MIN_EPISODES_TO_WEIGH) -> bool:
        """The current stage's rolling success is at least `rate`, over at least `min_episodes`
        of its episodes (fewer when the window is smaller)."""
        return len(self._results) >= min(min_episodes, self.window) and self.success_rate >= rate

    @property
    def results(self) -> list[bool]:
        """The current stage's window, oldest first (what a checkpoint keeps)."""
        return list(self._results)

    @property
    def success_rate(self) -> float:
        return sum(self._results) / len(self._results) if self._results else 0.0

    @property
    def finished(self) -> bool:
        """On the last stage and at or above the final threshold there."""
        return self.stage == len(self.stages) - 1 and self._promotable(self.final_threshold)

    def _promotable(self, threshold: float) -> bool:
        return len(self._results) == self.window and self.success_rate >= threshold

    def frames_on_stage(self, frames: int) -> int:
        """Frames played on the current stage when the run stands at `frames`."""
        return frames - self.stage_start_frames

    def _out_of_frames(self, frames: int) -> bool:
        return self.stage_frames > 0 and self.frames_on_stage(frames) >= self.stage_frames

    def record(self, episodes: Iterable[Episode], frames: int = 0) -> bool:
        """Count finished episodes of the current stage's env; True when this promoted a stage.

        `frames` is the run's frame count after them, for the stage budget. Episodes of other
        envs (a rollout collected before the last promotion) are ignored. The last stage is
        never left: it trains until the run's own budget or the threshold ends the run.
        """
        for ep in episodes:
            if ep.env_id == self.env_id:
                self._results.append(ep.success)
        if self.stage == len(self.stages) - 1:
            return False
        reason = "threshold" if self._promotable(self.threshold) else "frames" if self._out_of_frames(frames) else None
        if reason is None:
            return False
        self.stage += 1
        self.stage_start_frames = frames
        self.promoted_by = reason
        self._results.clear()
        return True
