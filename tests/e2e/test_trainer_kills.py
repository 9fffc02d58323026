"""Trainer faults (issue 8): one real training run killed with SIGKILL at ten random points.

After every kill: the checkpoint loads (a kill mid-write leaves the previous one whole), the
frames lost are at most one checkpoint interval, the collector subprocess does not outlive its
learner, and `--resume` continues from the checkpoint. At the end the run has its full budget
and its log.csv holds every update exactly once, in order.
"""

from __future__ import annotations

import csv
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

from lgrl_trainer.runs.checkpoint import CHECKPOINT_NAME, load_checkpoint

KILLS = 10
NUM_ENVS, ROLLOUT_LEN, BATCH = 4, 16, 64
FRAMES_PER_UPDATE = NUM_ENVS * ROLLOUT_LEN
SAVE_EVERY = 2
INTERVAL_FRAMES = SAVE_EVERY * FRAMES_PER_UPDATE
# Far more than ten short lives can train, however fast the machine (200 updates were once trained
# within ten lives on an idle 2-core box), so every kill lands mid-run; the last life sets its own budget.
BUDGET = 5000 * FRAMES_PER_UPDATE
TRAIN = [sys.executable, "-m", "lgrl_trainer.cli", "--log-level", "WARNING", "train", "--env", "DoorKey5x5",
         "--method", "base", "--num-envs", str(NUM_ENVS), "--rollout-len", str(ROLLOUT_LEN), "--batch-size", str(BATCH),
         "--save-every", str(SAVE_EVERY), "--no-tensorboard", "--seed", "5"]  # fmt: skip


def _rows(run_dir: Path) -> list[dict[str, str]]:
    path = run_dir / "log.csv"
    if not path.exists():
        return []
    text = path.read_text()
    return list(csv.DictReader(text[: text.rfind("\n") + 1].splitlines()))


def _children(pid: int) -> list[int]:
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return [int(c) for c in f.read().split()]
    except FileNotFoundError:
        return []


def _gone(pid: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        try:  # a zombie of an exited child counts as gone
            if open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0] == "Z":
                return True
        except FileNotFoundError:
            return True
        time.sleep(0.1)
    return False


def _live_until_killed(argv: list[str], run_dir: Path, rng: random.Random, log_path: Path) -> tuple[int, list[int]]:
    """Start the trainer, let it log one new update, kill it after a random extra while; the
    frames of its last logged update and the pids of its children at the kill."""
    before = len(_rows(run_dir))
    with open(log_path, "ab") as log:
        proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 180
    while len(_rows(run_dir)) <= before:
        assert proc.poll() is None, f"the trainer exited with {proc.returncode}:\n{log_path.read_text()[-3000:]}"
        assert time.monotonic() < deadline, "no new update logged in 180 s"
        time.sleep(0.05)
    time.sleep(rng.uniform(0.0, 1.5))  # anywhere: mid-rollout, mid-update, mid-checkpoint
    children = _children(proc.pid)
    proc.send_signal(signal.SIGKILL)
    assert proc.wait(timeout=30) == -signal.SIGKILL
    rows = _rows(run_dir)
    return int(rows[-1]["frames"]), children


def test_ten_sigkills_lose_at_most_one_checkpoint_interval_each(tmp_path: Path) -> None:
    rng = random.Random(2026)
    run_dir, log_path = tmp_path / "run", tmp_path / "trainer.log"
    argv = TRAIN + ["--frames", str(BUDGET), "--run-dir", str(run_dir)]
    for kill in range(KILLS):
        resume = ["--resume"] if (run_dir / "run.json").exists() else []
        logged_frames, children = _live_until_killed(argv + resume, run_dir, rng, log_path)
        for child in children:
            assert _gone(child, 15), f"kill {kill}: the collector {child} outlived its learner"
        if not (run_dir / CHECKPOINT_NAME).exists():
            # killed before its first checkpoint landed: the row of the update that writes it
            # comes first, so at most one interval is logged, as below
            assert logged_frames <= INTERVAL_FRAMES, f"kill {kill}: {logged_frames} frames logged, no checkpoint"
            continue
        saved = load_checkpoint(run_dir)["state"]  # raises if the kill left a half-written file
        assert saved.frames == saved.update * FRAMES_PER_UPDATE
        lost = logged_frames - saved.frames
        assert 0 <= lost <= INTERVAL_FRAMES, f"kill {kill}: {lost} frames past the checkpoint, interval {INTERVAL_FRAMES}"

    # The last life runs to a budget a few updates past the checkpoint and exits 0.
    saved = load_checkpoint(run_dir)["state"]
    final = saved.frames + 3 * FRAMES_PER_UPDATE
    done = subprocess.run(TRAIN + ["--frames", str(final), "--run-dir", str(run_dir), "--resume"],
                          capture_output=True, timeout=240)  # fmt: skip
    assert done.returncode == 0, done.stderr.decode()[-3000:]
    rows = _rows(run_dir)
    assert [int(r["update"]) for r in rows] == list(range(1, len(rows) + 1)), "an update logged twice or skipped"
    assert [int(r["frames"]) for r in rows] == [FRAMES_PER_UPDATE * (i + 1) for i in range(len(rows))]
    assert int(rows[-1]["frames"]) == final == load_checkpoint(run_dir)["state"].frames
    assert saved.update >= KILLS // 2, f"ten lives made only {saved.update} checkpointed updates"
