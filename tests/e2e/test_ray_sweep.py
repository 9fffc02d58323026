"""The experiment driver's tasks on a two-node Ray cluster on loopback (conftest.ray_cluster): the
order rules of RayTasks with real subprocess tasks, and a `--small` sweep with `--ray-address`
whose results land where a local sweep puts them, spread over both nodes, and which a rerun skips."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from lgrl_trainer.tools.ray_tasks import RayTasks

DRIVER = [sys.executable, "-m", "lgrl_trainer.experiments", "--log-level", "INFO"]


class _Step:
    """A RayTasks task: a real subprocess that notes its start (and whether what it waits for was
    done by then) and, unless told to fail, leaves a marker that makes it done."""

    def __init__(self, tmp: Path, label: str, after: _Step | None = None, fail: bool = False) -> None:
        self.label, self.after, self.fail = label, after, fail
        self.marker, self.log_file, self.order = tmp / f"{label}.done", tmp / "tasks.log", tmp / "order.txt"

    @property
    def done(self) -> bool:
        return self.marker.exists()

    @property
    def ready(self) -> bool:
        return self.after is None or self.after.done

    def prepare(self) -> None:
        pass

    def argv(self, planner_url: str) -> list[str]:
        waited = "" if self.after is None else str(self.after.marker)
        code = (f"import os, sys, time; open({str(self.order)!r}, 'a').write({self.label!r} + "
                f"(' after-done' if {waited!r} and os.path.exists({waited!r}) else '') + '\\n'); time.sleep(0.3); "
                + ("sys.exit(1)" if self.fail else f"open({str(self.marker)!r}, 'w').close()"))
        return [sys.executable, "-c", code]

    def finished(self, returncode: int, wall_s: float) -> None:
        pass


def test_an_evaluation_runs_once_its_run_is_done_and_those_of_a_failed_run_are_dropped(tmp_path: Path, ray_cluster: str) -> None:
    a = _Step(tmp_path, "train-a")
    b = _Step(tmp_path, "train-b", fail=True)
    tasks = [a, _Step(tmp_path, "eval-a", after=a), b, _Step(tmp_path, "eval-b", after=b), _Step(tmp_path, "train-c")]
    with RayTasks(1, address=ray_cluster) as runner:
        failed = runner.run(tasks, "http://unused")
    assert failed == ["train-b", "eval-b"]
    assert (tmp_path / "order.txt").read_text().split("\n")[:-1] == ["train-a", "eval-a after-done", "train-b", "train-c"]

    # Two at a time: the evaluation is passed over while its run trains, then starts after it.
    two = tmp_path / "two"
    two.mkdir()
    a, c = _Step(two, "train-a"), _Step(two, "train-c")
    with RayTasks(2, address=ray_cluster) as runner:
        assert runner.run([a, _Step(two, "eval-a", after=a), c], "http://unused") == []
    started = (two / "order.txt").read_text().split("\n")[:-1]
    assert sorted(started[:2]) == ["train-a", "train-c"] and started[2] == "eval-a after-done"


def test_a_small_sweep_on_the_cluster_lands_in_the_same_layout_and_resumes(tmp_path: Path, ray_cluster: str) -> None:
    res, runs = tmp_path / "results", tmp_path / "runs"
    cmd = [*DRIVER, "convergence", "--small", "--tasks", "mixed", "--methods", "lgrl", "--seeds", "1,2", "--frames", "256",
           "--episodes", "2", "--ray-address", ray_cluster, "--results-dir", str(res), "--runs-dir", str(runs)]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-4000:]
    assert f"Ray cluster at {ray_cluster}" in out.stderr
    mixed = res / "convergence" / "mixed"
    for seed in (1, 2):
        assert json.loads((runs / "convergence" / "mixed" / "lgrl" / f"seed{seed}" / "done.json").read_text())["frames_trained"] == 256
        for short in ("UnlockPickup", "GoToObject"):
            e = json.loads((mixed / "eval" / f"lgrl_seed{seed}_{short}.json").read_text())
            assert e["episodes"] == 2 and e["frames_trained"] == 256
    assert (mixed / "summary.json").exists()
    # Two tasks at a time on two one-CPU nodes: both nodes ran some.
    logs = "".join(p.read_text() for p in runs.rglob("*.log")) + "".join(p.read_text() for p in res.rglob("eval.log"))
    assert set(re.findall(r"# on Ray node (127\.0\.0\.\d)", logs)) == {"127.0.0.2", "127.0.0.3"}

    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "done, skipped" in again.stderr and "Ray cluster at" not in again.stderr


_DRIVER_SCRIPT = """
import sys, time
from pathlib import Path
from lgrl_trainer.tools.ray_tasks import RayTasks

tmp = Path(sys.argv[2])

class Long:
    label, done, ready, log_file = "long", False, True, tmp / "long.log"
    def prepare(self): pass
    def finished(self, returncode, wall_s): (tmp / "finished").write_text(str(returncode))
    def argv(self, planner_url):
        # Stands in for a trainer: runs for minutes, and on SIGTERM notes it and exits 143.
        code = ("import signal, sys, time, pathlib; p = pathlib.Path(sys.argv[1]); "
                "signal.signal(signal.SIGTERM, lambda *a: (p.joinpath('got-sigterm').write_text('x'), sys.exit(143))); "
                "p.joinpath('started').write_text('x'); time.sleep(600)")
        return [sys.executable, "-c", code, str(tmp)]

with RayTasks(1, address=sys.argv[1] or None) as runner:
    runner.run([Long()], "http://unused")
"""


def _as_a_background_job() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _driver_state(driver: subprocess.Popen, tmp_path: Path) -> str:
    """What a failed wait has to go on: whether the driver is still up (it is stopped to read its
    stderr) and what the task's log holds."""
    running = driver.poll() is None
    masks = ""
    if running:
        status = Path(f"/proc/{driver.pid}/status")
        if status.exists():  # a blocked or ignored SIGTERM shows here
            masks = " ".join(line for line in status.read_text().splitlines() if line.startswith(("SigBlk", "SigIgn", "SigCgt")))
        driver.kill()
    _, err = driver.communicate(timeout=10)
    log_file = tmp_path / "long.log"
    task_log = log_file.read_text() if log_file.exists() else "(no task log)"
    return f"driver {'still running ' + masks if running else f'exited {driver.returncode}'}; stderr: {err[-2000:]!r}; task log: {task_log[-1000:]!r}"


@pytest.mark.parametrize("where", ["cluster", "local"])
def test_sigterm_to_the_driver_stops_a_running_task_with_sigterm(tmp_path: Path, ray_cluster: str, where: str) -> None:
    script = tmp_path / "driver.py"
    script.write_text(_DRIVER_SCRIPT)
    address = ray_cluster if where == "cluster" else ""  # local: the driver's own Ray instance
    # Started as a shell starts `cmd &`: SIGINT ignored, which Ray's processes inherit and which
    # turns Ray's cancel (an interrupt of the task's main thread) into nothing unless the task undoes it.
    driver = subprocess.Popen([sys.executable, str(script), address, str(tmp_path)], stderr=subprocess.PIPE, text=True,
                              preexec_fn=_as_a_background_job)
    try:
        deadline = time.monotonic() + 120
        while not (tmp_path / "started").exists():
            assert driver.poll() is None and time.monotonic() < deadline, driver.stderr.read() if driver.poll() is not None else "no start"
            time.sleep(0.2)
        driver.send_signal(signal.SIGTERM)
        # The task's command gets SIGTERM at once (a trainer then checkpoints), not when it ends.
        deadline = time.monotonic() + 30
        while not (tmp_path / "got-sigterm").exists():
            assert time.monotonic() < deadline, f"the running command never got SIGTERM; {_driver_state(driver, tmp_path)}"
            time.sleep(0.2)
        assert driver.wait(timeout=60) != 0
        assert (tmp_path / "finished").read_text() == "130"
    finally:
        if driver.poll() is None:
            driver.kill()


def test_the_wait_after_sigterm_lets_repeated_cancels_pass() -> None:
    # The driver repeats its cancel; in the worker each repeat is a KeyboardInterrupt, raised here
    # every 0.1 s by a timer. The wait must sit them out and return the command's own exit code.
    from lgrl_trainer.tools.ray_tasks import _wait_ignoring_interrupts

    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    proc = subprocess.Popen([sys.executable, "-c", "import time, sys; time.sleep(1.0); sys.exit(7)"])
    previous = signal.signal(signal.SIGALRM, interrupt)
    signal.setitimer(signal.ITIMER_REAL, 0.1, 0.1)
    try:
        t0 = time.monotonic()
        code = _wait_ignoring_interrupts(proc, 30.0)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    assert code == 7 and time.monotonic() - t0 >= 0.9
    stuck = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        assert _wait_ignoring_interrupts(stuck, 0.5) is None  # past its time: the caller kills it
    finally:
        stuck.kill()
        stuck.wait()
