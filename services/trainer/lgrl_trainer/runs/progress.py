"""Live progress bars of `lgrl-trainer train` (frames) and `lgrl-trainer eval` (episodes).

On a terminal a bar (rich) shows done / total, the share done, the rate (frames or episodes per
second), the time elapsed and the time left, and a few figures of the run; it is redrawn in place
and stays on screen, final, when the command ends. Where stderr is not a terminal (a log file, CI,
a pipe) nothing of it is written: the commands log their usual lines instead. `--progress` and
`--no-progress` choose either way; the default is a bar exactly when stderr is a terminal.

While a bar is live, the log records of this process go to rich's console, which prints them above
the bar instead of through it.
"""

from __future__ import annotations

import argparse
import logging
import sys
from typing import IO, Any

from rich.console import Console
from rich.file_proxy import FileProxy
from rich.progress import (
    BarColumn,
    Progress,
    ProgressColumn,
    Task,
    TaskProgressColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Column
from rich.text import Text

PROGRESS_HELP = "a live progress bar with rate and ETA on stderr (default: only when stderr is a terminal)"


def add_progress_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None, help=PROGRESS_HELP)


def wanted(progress: bool | None, stream: IO[str] | None = None) -> bool:
    """`progress` as given (--progress / --no-progress), else whether `stream` (stderr) is a terminal."""
    if progress is not None:
        return progress
    stream = sys.stderr if stream is None else stream
    isatty = getattr(stream, "isatty", None)
    return bool(isatty is not None and isatty())


class ProgressBar:
    """One bar of `total` `unit`s, drawn on `stream` (stderr) until close().

    `update(completed, info=...)` and `advance(steps, ...)` move it (`info`: the text after the
    timings, the run's figures; `description`: the text before the bar). The rate and the time left
    are rich's estimates over the last 30 s, from the second step on (the first, a resumed run's
    frames so far included, is not a rate)."""

    def __init__(self, total: int, unit: str, rate_unit: str, *, description: str = "", stream: IO[str] | None = None) -> None:
        self._stream = sys.stderr if stream is None else stream
        self.console = Console(file=self._stream, force_terminal=True, highlight=False)

        def fixed() -> Column:  # never wrapped: on a narrow terminal the bar and the info give way first
            return Column(no_wrap=True)

        self._progress = Progress(
            TextColumn("{task.description}", table_column=fixed()),
            BarColumn(bar_width=24),
            TextColumn("{task.completed:,.0f}/{task.total:,.0f} " + unit, table_column=fixed()),
            TaskProgressColumn(table_column=fixed()),
            RateColumn(rate_unit, table_column=fixed()),
            TimeElapsedColumn(table_column=fixed()),
            TextColumn("ETA", table_column=fixed()),
            TimeRemainingColumn(table_column=fixed()),
            # The info takes the room left (expand): cut short with an ellipsis, never wrapped.
            TextColumn("{task.fields[info]}", table_column=Column(no_wrap=True, overflow="ellipsis", ratio=1)),
            console=self.console,
            expand=True,
            redirect_stdout=False,  # stdout may be a file (eval's table): never drawn on
            redirect_stderr=self._stream is sys.stderr,
        )
        self._task = self._progress.add_task(description, total=total, info="")
        self._handlers: list[tuple[logging.StreamHandler, Any]] = []
        self._live = False

    def update(self, completed: int, **fields: Any) -> None:
        self._progress.update(self._task, completed=completed, **fields)
        self._start()

    def advance(self, steps: int = 1, **fields: Any) -> None:
        self._progress.update(self._task, advance=steps, **fields)
        self._start()

    def _start(self) -> None:
        """Drawn from the first step on (not at 0 first); log records then go above the bar."""
        if self._live:
            return
        self._live = True
        self._progress.start()
        # Log handlers hold the stream they were given, not sys.stderr: point them at the console.
        proxy = FileProxy(self.console, self._stream)
        for handler in logging.getLogger().handlers:
            if isinstance(handler, logging.StreamHandler) and handler.stream is self._stream:
                self._handlers.append((handler, handler.setStream(proxy)))

    def close(self) -> None:
        """Draw it once more, final, and give the stream back to the log handlers."""
        if not self._live:
            return
        self._live = False
        self._progress.stop()
        for handler, old in self._handlers:
            handler.setStream(old)
        self._handlers.clear()


class RateColumn(ProgressColumn):
    """Units per second over the last half minute (rich's estimate): `1,234 fps`, `5.2 episodes/s`."""

    def __init__(self, unit: str, table_column: Column | None = None) -> None:
        self.unit = unit
        super().__init__(table_column=table_column)

    def render(self, task: Task) -> Text:
        speed = task.finished_speed or task.speed
        if speed is None:
            return Text(f"- {self.unit}", style="progress.data.speed")
        return Text(f"{speed:,.0f} {self.unit}" if speed >= 100 else f"{speed:.1f} {self.unit}", style="progress.data.speed")
