"""The soak's trainer workers: `lgrl-trainer train` subprocesses against the planner, their figures
read from their log.csv and their log."""

from __future__ import annotations

import argparse
import logging
import signal
import subprocess
from dataclasses import dataclass
from pathlib import Path

from lgrl_trainer.planning.planner_process import console_script
from lgrl_trainer.runs.run_log import read_rows

log = logging.getLogger(__name__)

# The trainers' envs, half the slots each. Untrained agents seldom complete UnlockPickup's subgoals
# (10 decisions in 4,096 frames, measured) but do destroy its box (a rule "no plan" answer);
# GoToObject-6x6's short episodes give a decision every ~3 frames.
DEFAULT_ENV = "MiniGrid-GoToObject-6x6-N2-v0,MiniGrid-UnlockPickup-v0"
SIGTERM_EXIT = 128 + signal.SIGTERM  # train.py's exit code when stopped by SIGTERM, checkpoint saved
OUTAGE_MARK = "unreachable ("  # planner_client.HttpPlanner's warning on each failed attempt it retries
STOP_GRACE_S = 60.0  # a trainer stops after its current update and a checkpoint: seconds on a loaded machine


@dataclass
class WorkerTotals:
    updates: int = 0
    requests: int = 0
    errors: int = 0
    no_plan: int = 0


class TrainerWorker:
    """One `lgrl-trainer train` subprocess; its figures come from its log.csv and its log."""

    def __init__(self, index: int, planner_url: str, run_dir: Path, args: argparse.Namespace) -> None:
        self.index, self.run_dir = index, run_dir
        self.log_path = run_dir.with_suffix(".log")
        self.cmd = [
            console_script("lgrl-trainer"), "train", "--method", "lgrl", "--env", args.env, "--planner-url", planner_url,
            "--run-dir", str(run_dir), "--frames", str(10**9), "--num-envs", str(args.num_envs), "--rollout-len", str(args.rollout_len),
            "--no-concurrent", "--threads", "1", "--no-tensorboard", "--save-every", "1000000", "--seed", str(args.seed + index),
        ]  # fmt: skip  (frames: far more than any window; the run ends by SIGTERM)
        self.proc: subprocess.Popen | None = None
        self.exit_code: int | None = None
        self.alive_until_stop = False

    def start(self) -> None:
        self.run_dir.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "ab") as out:
            self.proc = subprocess.Popen(self.cmd, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)

    def exited(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def totals(self) -> WorkerTotals:
        """Sums over the complete rows of log.csv so far (a row being written is left out)."""
        path = self.run_dir / "log.csv"
        totals = WorkerTotals()
        for row in read_rows(path) if path.exists() else []:
            totals.updates += 1
            totals.requests += int(row["planner/requests"])
            totals.errors += int(row["planner/errors"])
            totals.no_plan += int(row.get("planner/no_plan") or 0)
        return totals

    def outage_retries(self) -> int:
        """Attempts HttpPlanner retried (transport errors, timeouts, 5xx): each logs one warning."""
        if not self.log_path.exists():
            return 0
        return sum(OUTAGE_MARK in line for line in self.log_path.read_text(errors="replace").splitlines())

    def signal_stop(self) -> None:
        """SIGTERM: train.py finishes its update, saves a checkpoint and exits 143."""
        assert self.proc is not None
        self.alive_until_stop = self.proc.poll() is None
        if self.alive_until_stop:
            self.proc.send_signal(signal.SIGTERM)

    def wait_stopped(self, grace_s: float) -> None:
        """Wait for the exit after signal_stop(); SIGKILL (and no exit code) past grace_s."""
        assert self.proc is not None
        try:
            self.exit_code = self.proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            log.error("trainer %d did not stop within %.0f s of SIGTERM; killing it (see %s)", self.index, grace_s, self.log_path)
            self.proc.kill()
            self.proc.wait()
            self.exit_code = None

    @property
    def clean_exit(self) -> bool:
        return self.alive_until_stop and self.exit_code in (0, SIGTERM_EXIT)

    def tail(self, lines: int = 15) -> str:
        text = self.log_path.read_text(errors="replace") if self.log_path.exists() else ""
        return "\n".join(text.splitlines()[-lines:])
