"""`python -m lgrl_trainer.diagnosis run` stopped with SIGTERM stops the trainer it started, which
saves its checkpoint; before, the trainer ran on unattended and a rerun would start a second one
on the same run directory."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

from procs import children, left_running, reap  # tests/e2e helper


def test_sigterm_stops_the_training_it_started_with_its_checkpoint(tmp_path: Path) -> None:
    run_dir = tmp_path / "runs" / "diagnosis" / "gotodoor-base-lr1e-3-s1"
    cmd = [sys.executable, "-m", "lgrl_trainer.diagnosis", "run", "--only", "gotodoor-base-lr1e-3", "--jobs", "1"]
    err_log = tmp_path / "driver.log"
    with open(err_log, "w") as err:
        proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=err, stderr=subprocess.STDOUT)
    trainer: set[int] = set()
    try:
        end = time.monotonic() + 240
        # one PPO update logged: the trainer's own SIGTERM handler is in place by then
        while not ((run_dir / "log.csv").exists() and len((run_dir / "log.csv").read_text().splitlines()) >= 2):
            assert proc.poll() is None, err_log.read_text()[-2000:]
            assert time.monotonic() < end, "no PPO update logged in 240 s"
            time.sleep(0.5)
        trainer = children(proc.pid)
        assert len(trainer) == 1
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=180)
        left = left_running(trainer)
    finally:
        reap(proc, trainer)
    text = err_log.read_text()
    assert proc.returncode == 128 + signal.SIGTERM, text[-2000:]
    assert not left, f"the trainer was left running: {left}"
    assert (run_dir / "checkpoint.pt").exists() and not (run_dir / "done.json").exists()
    assert "rerun the same command to resume" in text and "Traceback" not in text
