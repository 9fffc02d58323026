"""Per-update logs: `log.csv` (one row per update), TensorBoard scalars under `tb/`, and the
progress: a live bar on a terminal (lgrl_trainer.runs.progress; `--progress` / `--no-progress`
choose), one plain log line per update otherwise.

Metric names are hierarchical (`charts/success_rate`, `losses/value_loss`, `time/fps`); the CSV
uses the same names as its columns.
"""

from __future__ import annotations

import csv
import io
import logging
import sys
from pathlib import Path

from lgrl_trainer.runs.progress import ProgressBar, wanted

log = logging.getLogger(__name__)


def complete_text(path: Path) -> str:
    """A log.csv as it stands, up to its last line end, line ends as written: a run still
    training may be halfway through writing a row, and that row is left out."""
    with open(path, newline="") as f:
        text = f.read()
    return text[: text.rfind("\n") + 1]


def read_rows(path: Path) -> list[dict[str, str]]:
    """The complete rows of a log.csv (see complete_text), oldest first."""
    return list(csv.DictReader(io.StringIO(complete_text(path))))


def training_seconds(rows: list[dict[str, str]]) -> float:
    """Wall time a run spent training, over all its invocations, from its log rows: each process
    counts `time/elapsed_s` from its own start, so a value below the one before marks a resume.
    Unlike timing the process from outside, this survives a process killed without notice; only
    the updates after its last checkpoint, which the log drops on resume, are not counted."""
    total, last = 0.0, 0.0
    for row in rows:
        elapsed = float(row["time/elapsed_s"])
        if elapsed < last:
            total += last
        last = elapsed
    return total + last

COLUMNS: tuple[str, ...] = (
    "update",
    "frames",
    "charts/stage",
    "charts/env",
    "charts/episodes",
    "charts/return",
    "charts/success_rate",
    "charts/episode_length",
    "charts/subgoals_per_episode",
    "planner/calls",
    "planner/requests",
    "planner/errors",
    "planner/latency_ms",
    "planner/requests_per_vector_step",
    "losses/policy_loss",
    "losses/value_loss",
    "losses/entropy",
    "losses/approx_kl",
    "losses/clip_fraction",
    "losses/grad_norm",
    "time/fps",
    "time/collect_s",
    "time/update_s",
    "time/elapsed_s",
    "planner/no_plan",  # after the others: a log.csv written before a column still lines up on resume
    "planner/late",
    "planner/provisional",
    "planner/dropped",
    "planner/standby",
    "losses/distill_kl",
)

PER_ENV_METRICS: tuple[str, ...] = ("episodes", "success_rate", "return", "episode_length")
"""What a run over several envs logs for each one, as `env/<env id>/<metric>`: episodes ended
so far, and the others over that env's own rolling window."""


def per_env_columns(env_ids: list[str]) -> tuple[str, ...]:
    """The columns, after COLUMNS, of a run that logs each of `env_ids` on its own."""
    return tuple(f"env/{e}/{m}" for e in env_ids for m in PER_ENV_METRICS)


def _header(path: Path) -> list[str] | None:
    with open(path, newline="") as f:
        return next(csv.reader(f), None)


class RunLog:
    def __init__(self, run_dir: Path, tensorboard: bool = True, stream=None, resume_update: int | None = None,
                 extra_columns: tuple[str, ...] = (), progress: bool | None = None) -> None:
        """`resume_update`: the checkpoint's update when resuming; rows logged after it (by a run
        killed before its next checkpoint) are dropped, since those updates will run again.
        `extra_columns` follow COLUMNS in a new log; a log being resumed keeps its own header, so
        its rows line up whichever version of the trainer began it. `progress`: the live bar on
        `stream` (stderr) instead of a log line per update; None: when the stream is a terminal."""
        self.path = run_dir / "log.csv"
        new = not self.path.exists() or self.path.stat().st_size == 0
        self.columns = (*COLUMNS, *extra_columns) if new else tuple(_header(self.path) or COLUMNS)
        if resume_update is not None and not new:
            self._truncate(resume_update)
        self._file = open(self.path, "a", newline="")
        self._csv = csv.DictWriter(self._file, fieldnames=self.columns, extrasaction="ignore")
        if new:
            self._csv.writeheader()
        self._tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(str(run_dir / "tb"))
        self._stream = stream or sys.stderr
        self._show_bar = wanted(progress, self._stream)
        self._bar: ProgressBar | None = None

    def _truncate(self, last_update: int) -> None:
        # Complete rows only: a run killed while writing its last row left part of one behind.
        rows = [r for r in read_rows(self.path) if int(r["update"]) <= last_update]
        tmp = self.path.with_suffix(".csv.tmp")
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self.columns, extrasaction="ignore")
            writer.writeheader()
            writer.writerows(rows)
        tmp.replace(self.path)

    def write(self, row: dict[str, float | int | str], total_frames: int) -> None:
        self._csv.writerow(row)
        self._file.flush()
        step = int(row["frames"])
        if self._tb is not None:
            for key, value in row.items():
                if "/" in key and isinstance(value, (int, float)):
                    self._tb.add_scalar(key, value, step)
        self._progress(row, total_frames)

    def _progress(self, row: dict, total_frames: int) -> None:
        frames = int(row["frames"])
        text = (
            f"update {row['update']} frames {frames}/{total_frames} ({100 * frames / max(total_frames, 1):.0f}%) "
            f"fps {row['time/fps']:.0f} return {row['charts/return']:.3f} success {row['charts/success_rate']:.3f} "
            f"len {row['charts/episode_length']:.1f} stage {row['charts/stage']}"
        )
        if not self._show_bar:
            log.info(text)
            return
        if self._bar is None:  # drawn from the first update on (rich's rate leaves out its first step: a resume's frames)
            self._bar = ProgressBar(total_frames, "frames", "fps", description="train", stream=self._stream)
        self._bar.update(frames, info=(f"update {row['update']} return {row['charts/return']:.3f} "
                                       f"success {row['charts/success_rate']:.3f} len {row['charts/episode_length']:.1f} "
                                       f"stage {row['charts/stage']}"))

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        self._file.close()
        if self._tb is not None:
            self._tb.close()
