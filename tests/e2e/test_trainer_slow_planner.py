"""Training against a slow planner (issue 17): real processes, `lgrl-planner serve` behind
`lgrl-trainer latency-proxy --delay-ms 300` on loopback, and `lgrl-trainer train` against the proxy.

A slow planner does not stop or stall training: the run finishes on its budget with late answers
(envs going on by lgrl_trainer.rl.slot_planning's rules) and no planner errors. A slow planner that
then goes down still follows the outage rules: collection pauses once a request is older than
--planner-max-lag, and past --planner-deadline the run checkpoints and exits with code 3.
"""

from __future__ import annotations

import csv
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from lgrl_trainer.planning.planner_process import PlannerProcess
from lgrl_trainer.tools.latency_proxy import LatencyProxy
from test_trainer_planner_outage import csv_rows, spawn, spawned, tail, wait_until  # noqa: F401  (fixture)

TRAINER = [sys.executable, "-m", "lgrl_trainer.cli", "train", "--no-tensorboard", "--env", "MiniGrid-UnlockPickup-v0",
           "--method", "lgrl", "--num-envs", "16", "--rollout-len", "32", "--seed", "4"]


def test_training_with_a_planner_300_ms_away_finishes_with_late_answers(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    with PlannerProcess(tmp_path / "planner") as planner, LatencyProxy(planner.url, 300, tmp_path / "proxy.log") as proxy:
        out = subprocess.run([*TRAINER, "--frames", "4096", "--planner-url", proxy.url, "--run-dir", str(run_dir)],
                             capture_output=True, timeout=600)
    assert out.returncode == 0, out.stderr.decode()[-3000:]
    with open(run_dir / "log.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 8
    total = lambda key: sum(int(r[key]) for r in rows)
    assert total("planner/late") > 0 and total("planner/provisional") > 0
    assert total("planner/errors") == 0 and total("planner/requests") > 0
    # round trips as the collector's workers saw them: the proxy's 300 ms and the planner's own time
    assert all(float(r["planner/latency_ms"]) >= 300 for r in rows if float(r["planner/latency_ms"]))


def test_a_slow_planner_that_goes_down_pauses_collection_then_exits_3(tmp_path: Path, spawned: list[subprocess.Popen]) -> None:
    run_dir, log_path = tmp_path / "run", tmp_path / "trainer.log"
    with PlannerProcess(tmp_path / "planner") as planner, LatencyProxy(planner.url, 300, tmp_path / "proxy.log") as proxy:
        trainer = spawn(spawned, [*TRAINER, "--frames", "400000", "--planner-url", proxy.url, "--planner-deadline", "8",
                                  "--planner-max-lag", "2", "--save-every", "1", "--run-dir", str(run_dir)], log_path)
        wait_until("2 updates", lambda: len(csv_rows(run_dir)) >= 2, 300, trainer, log_path)
        planner.proc.send_signal(signal.SIGKILL)  # the proxy now answers 502: HttpPlanner retries
        try:
            rc = trainer.wait(timeout=300)
        except subprocess.TimeoutExpired:
            pytest.fail(f"the trainer did not exit within 300 s of the planner's death:\n{tail(log_path)}")
    text = log_path.read_text(errors="replace")
    assert rc == 3, tail(log_path)
    assert "the collector waits for them" in text and "--resume" in text, tail(log_path)
    assert (run_dir / "checkpoint.pt").exists()
    assert len(csv_rows(run_dir)) < 400000 // 512  # it stopped long before its budget
