"""The live progress bars of `train` and `eval` (lgrl_trainer.runs.progress): drawn on a terminal
(the real commands under a pseudo-terminal), never into a pipe or a file unless --progress says so,
where the commands keep their log lines; --no-progress turns the bar off on a terminal."""

from __future__ import annotations

import io
import os
import pty
import select
import subprocess
import sys
import time
from pathlib import Path

import pytest

from lgrl_trainer.runs.progress import wanted

TRAINER = str(Path(sys.executable).parent / "lgrl-trainer")
TRAIN = ["train", "--env", "MiniGrid-GoToObject-6x6-N2-v0", "--frames", "512", "--num-envs", "4", "--rollout-len", "64",
         "--no-concurrent", "--no-tensorboard"]
EVAL = ["eval", "--env", "GoToDoor", "--episodes", "4", "--agent", "scripted"]
BAR_MARKS = ("\x1b[", "━", "ETA")  # a terminal's control codes, the bar's glyph, the time-left column
TIMEOUT_S = 300


def in_terminal(args: list[str]) -> tuple[int, str]:
    """The command's exit code and all it wrote, stdout and stderr both on a pseudo-terminal."""
    master, slave = pty.openpty()
    env = {**os.environ, "COLUMNS": "160", "LINES": "40"}
    proc = subprocess.Popen([TRAINER, *args], stdin=slave, stdout=slave, stderr=slave, env=env, close_fds=True)
    os.close(slave)
    chunks, deadline = [], time.monotonic() + TIMEOUT_S
    try:
        while time.monotonic() < deadline:
            if select.select([master], [], [], 0.5)[0]:
                try:
                    data = os.read(master, 65536)
                except OSError:  # EIO: the command has exited and closed its end
                    break
                if not data:
                    break
                chunks.append(data)
            elif proc.poll() is not None:
                break
    finally:
        os.close(master)
        if proc.poll() is None:
            proc.kill()
    return proc.wait(timeout=30), b"".join(chunks).decode(errors="replace")


def in_pipes(args: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run([TRAINER, *args], capture_output=True, text=True, timeout=TIMEOUT_S)


def test_train_draws_the_bar_on_a_terminal(tmp_path: Path) -> None:
    code, out = in_terminal([*TRAIN, "--run-dir", str(tmp_path / "run")])
    assert code == 0, out[-3000:]
    assert all(mark in out for mark in BAR_MARKS), out[-3000:]
    assert "512/512 frames" in out and "100%" in out and "fps" in out
    assert "update 2 frames 512/512" not in out  # the bar replaces the per-update log line


def test_train_into_a_pipe_logs_lines_and_draws_no_bar(tmp_path: Path) -> None:
    result = in_pipes([*TRAIN, "--run-dir", str(tmp_path / "run")])
    assert result.returncode == 0, result.stderr[-3000:]
    assert "update 1 frames 256/512" in result.stderr and "update 2 frames 512/512" in result.stderr
    assert not any(mark in result.stderr + result.stdout for mark in BAR_MARKS)


def test_eval_draws_the_bar_on_a_terminal_and_not_with_no_progress() -> None:
    code, out = in_terminal(EVAL)
    assert code == 0, out[-3000:]
    assert all(mark in out for mark in BAR_MARKS), out[-3000:]
    assert "4/4 episodes" in out and "episodes/s" in out
    assert "success 1.000, avg steps" in out and "avg steps: over all episodes" in out  # log line and table still there

    code, out = in_terminal([*EVAL, "--no-progress"])
    assert code == 0, out[-3000:]
    assert "━" not in out and "ETA" not in out and "episodes/s" not in out
    assert "avg steps: over all episodes" in out


def test_eval_into_a_pipe_draws_no_bar_unless_asked() -> None:
    result = in_pipes(EVAL)
    assert result.returncode == 0, result.stderr[-3000:]
    assert not any(mark in result.stderr + result.stdout for mark in BAR_MARKS)
    assert "success 1.000, avg steps" in result.stderr

    forced = in_pipes([*EVAL, "--progress"])
    assert forced.returncode == 0, forced.stderr[-3000:]
    assert "4/4 episodes" in forced.stderr and "ETA" in forced.stderr
    assert "━" not in forced.stdout and "ETA" not in forced.stdout  # the table on stdout stays plain


class _Stream(io.StringIO):
    def __init__(self, tty: bool) -> None:
        super().__init__()
        self._tty = tty

    def isatty(self) -> bool:
        return self._tty


@pytest.mark.parametrize(("flag", "tty", "expected"), [
    (None, True, True), (None, False, False), (True, False, True), (False, True, False),
])
def test_the_default_follows_the_terminal_and_the_flag_decides(flag: bool | None, tty: bool, expected: bool) -> None:
    assert wanted(flag, _Stream(tty)) is expected
