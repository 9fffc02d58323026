"""`python -m lgrl_trainer.diagnosis run` stopped with SIGTERM stops the trainer it started, which
saves its checkpoint; before, the trainer ran on unattended and a rerun would start a second one
on the same run directory."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path


def _children(pid: int) -> set[int]:
    found = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            state, ppid = stat.read_text().rsplit(")", 1)[1].split()[:2]
        except (OSError, ValueError):
            continue
        if int(ppid) == pid and state != "Z":
            found.add(int(stat.parent.name))
    return found


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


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
        trainer = _children(proc.pid)
        assert len(trainer) == 1
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
        for pid in trainer:
            if _alive(pid):
                subprocess.run(["kill", "-9", str(pid)], check=False)
    text = err_log.read_text()
    assert proc.returncode == 128 + signal.SIGTERM, text[-2000:]
    assert not [p for p in trainer if _alive(p)], "the trainer was left running"
    assert (run_dir / "checkpoint.pt").exists() and not (run_dir / "done.json").exists()
    assert "rerun the same command to resume" in text and "Traceback" not in text
