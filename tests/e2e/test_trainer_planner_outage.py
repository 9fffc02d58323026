"""A planner outage in the middle of a real training run does not stop it (issue 4, checks).

Real processes, no mocks: `lgrl-planner serve` on a free port, `lgrl-trainer train` against it.
Once the trainer has logged a few updates the planner is stopped, with SIGTERM or SIGKILL
(issue 8: planner faults); the trainer's
planner client must log that it retries (and not crash); the planner is started again on the
same port and data dir; the run must then finish with exit 0 on its full frame budget, its CSV
must go on with updates after the restart, and the restarted planner must have traced new
decisions of this run. After a SIGKILL, the traces read before the kill are all still there, the
trace database and the cache pass their integrity checks, and no decision is recorded twice
(each plan request carries a request_id; the trace store keeps one record per id).
"""

from __future__ import annotations

import csv
import io
import json
import os
import signal
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import pytest

from planner_server import console_script, free_port, wait_ready  # tests/e2e helper

ENV_ID = "MiniGrid-UnlockPickup-v0"
FRAMES = 40_000  # 16 envs x 32 steps = 512 frames per update: 79 updates, 7-45 s on 2 idle to busy cores
NUM_ENVS, ROLLOUT_LEN = 16, 32
SEED = 3
UPDATES_BEFORE_OUTAGE = 3
OUTAGE_S = 5.0  # how long the planner stays down at least, counted from its stop
RETRY_LINE = "unreachable"  # HttpPlanner's warning: "planner at URL unreachable (...), retrying in ..."
BACK_LINE = "is back after"  # HttpPlanner's info line once a request goes through again


def stop_process_group(proc: subprocess.Popen, grace_s: float = 20.0) -> None:
    """SIGTERM the process's group (it was started in its own session), then SIGKILL what is left."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            pass
        except ProcessLookupError:
            pass
    try:
        os.killpg(proc.pid, signal.SIGKILL)  # children (the trainer's collector) that outlived it
    except ProcessLookupError:
        pass
    if proc.poll() is None:
        proc.wait(timeout=10)


@pytest.fixture()
def spawned() -> Iterator[list[subprocess.Popen]]:
    """Processes a test starts; whatever is still running at teardown (a failed test) is stopped."""
    procs: list[subprocess.Popen] = []
    yield procs
    for proc in procs:
        stop_process_group(proc)


def spawn(procs: list[subprocess.Popen], argv: list[str], log_path: Path) -> subprocess.Popen:
    with open(log_path, "ab") as log:
        proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    procs.append(proc)
    return proc


def tail(path: Path, chars: int = 4000) -> str:
    return path.read_text(errors="replace")[-chars:] if path.exists() else "(no log)"


def csv_rows(run_dir: Path) -> list[dict[str, str]]:
    """The complete lines of the run's log.csv so far (the trainer may be writing the last one)."""
    path = run_dir / "log.csv"
    if not path.exists():
        return []
    text = path.read_text()
    text = text[: text.rfind("\n") + 1]
    return list(csv.DictReader(io.StringIO(text)))


def wait_until(what: str, done: Callable[[], bool], timeout_s: float, trainer: subprocess.Popen, log_path: Path) -> None:
    deadline = time.monotonic() + timeout_s
    while not done():
        if trainer.poll() is not None:
            pytest.fail(f"the trainer exited with {trainer.returncode} while waiting for {what}:\n{tail(log_path)}")
        if time.monotonic() > deadline:
            pytest.fail(f"no {what} after {timeout_s:.0f}s:\n{tail(log_path)}")
        time.sleep(0.2)


def all_traces(url: str, limit: int = 500, **filters: str) -> list[dict]:
    """Every trace that matches `filters` (run_id=, episode_id=), following next_cursor to the end."""
    traces: list[dict] = []
    cursor: str | None = None
    while True:
        params: dict[str, str | int] = {**filters, "limit": limit}
        if cursor:
            params["cursor"] = cursor
        page = httpx.get(f"{url}/v1/traces", params=params, timeout=30).raise_for_status().json()
        traces.extend(page["traces"])
        cursor = page["next_cursor"]
        if not cursor:
            return traces


class RestartablePlanner:
    """`lgrl-planner serve` on one fixed port and data dir that can be stopped and started again."""

    def __init__(self, procs: list[subprocess.Popen], tmp_path: Path) -> None:
        self.procs = procs
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.data_dir = tmp_path / "planner-data"
        self.log_path = tmp_path / "planner.log"
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        argv = [console_script("lgrl-planner"), "serve", "--host", "127.0.0.1", "--port", str(self.port),
                "--data-dir", str(self.data_dir)]  # fmt: skip
        self.proc = spawn(self.procs, argv, self.log_path)
        wait_ready(self.url, self.proc, self.log_path, timeout_s=90)

    def stop(self, sig: signal.Signals = signal.SIGTERM) -> None:
        assert self.proc is not None
        self.proc.send_signal(sig)
        rc = self.proc.wait(timeout=30)
        # uvicorn shuts down cleanly, then re-raises the signal it caught: -SIGTERM is a clean stop
        assert rc in (0, -sig), f"the planner exited with {rc} on {sig.name}:\n{tail(self.log_path)}"


def check_stores(data_dir: Path) -> None:
    """SQLite's integrity check on every database of the planner's data dir, diskcache's own."""
    import sqlite3

    import diskcache

    databases = list(data_dir.rglob("*.sqlite3")) + list(data_dir.rglob("*.db"))
    assert databases, f"no database under {data_dir}"
    for db in databases:
        with sqlite3.connect(db) as conn:
            assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok", db
    for index in data_dir.rglob("cache.db"):
        with diskcache.Cache(str(index.parent)) as cache:
            assert cache.check() == [], f"diskcache at {index.parent} reports problems"


@pytest.mark.parametrize("stop_signal", [signal.SIGTERM, signal.SIGKILL], ids=["sigterm", "sigkill"])
def test_training_rides_out_a_planner_restart(tmp_path: Path, spawned: list[subprocess.Popen], stop_signal: signal.Signals) -> None:
    planner = RestartablePlanner(spawned, tmp_path)
    planner.start()
    run_dir, log_path = tmp_path / "run", tmp_path / "trainer.log"
    trainer = spawn(spawned, [
        console_script("lgrl-trainer"), "train", "--no-tensorboard", "--env", ENV_ID, "--method", "lgrl",
        "--planner-url", planner.url, "--frames", str(FRAMES), "--num-envs", str(NUM_ENVS),
        "--rollout-len", str(ROLLOUT_LEN), "--planner-deadline", "60", "--seed", str(SEED), "--run-dir", str(run_dir),
        # Each step waits for its answers, so the outage holds the run where it is: by default the
        # envs go on with provisional subgoals, and on an idle machine the whole budget can then be
        # trained inside the outage, leaving no update after the restart to check.
        "--planner-sync",
    ], log_path)  # fmt: skip

    wait_until(f"{UPDATES_BEFORE_OUTAGE} updates in log.csv", lambda: len(csv_rows(run_dir)) >= UPDATES_BEFORE_OUTAGE,
               240, trainer, log_path)  # fmt: skip
    run_id = json.loads((run_dir / "run.json").read_text())["run_id"]
    traced_before = {t["id"] for t in all_traces(planner.url, run_id=run_id)}
    stopped_at = time.monotonic()
    planner.stop(stop_signal)
    wait_until("retry line from the planner client", lambda: RETRY_LINE in log_path.read_text(errors="replace"),
               60, trainer, log_path)  # fmt: skip
    time.sleep(max(0.0, OUTAGE_S - (time.monotonic() - stopped_at)))
    assert trainer.poll() is None, f"the trainer stopped during the outage:\n{tail(log_path)}"
    updates_at_restart = len(csv_rows(run_dir))
    restarted_wall = time.time()
    planner.start()

    try:
        rc = trainer.wait(timeout=300)
    except subprocess.TimeoutExpired:
        pytest.fail(f"the trainer did not finish within 300s of the planner restart:\n{tail(log_path)}")
    log_text = log_path.read_text(errors="replace")
    assert rc == 0, f"trainer exit code {rc}:\n{tail(log_path)}"
    assert "Traceback" not in log_text, tail(log_path)
    retry_lines = [line for line in log_text.splitlines() if RETRY_LINE in line]
    assert "retrying in" in retry_lines[0] and planner.url in retry_lines[0], retry_lines[0]
    assert BACK_LINE in log_text, "no line saying the planner is back:\n" + tail(log_path)

    # The CSV goes on through the outage: every update once, in order, each one a full rollout,
    # several of them after the restart, and no planner errors (an outage is retried, not counted).
    rows = csv_rows(run_dir)
    frames_per_update = NUM_ENVS * ROLLOUT_LEN
    assert [int(r["update"]) for r in rows] == list(range(1, len(rows) + 1))
    assert [int(r["frames"]) for r in rows] == [frames_per_update * (i + 1) for i in range(len(rows))]
    assert int(rows[-1]["frames"]) >= FRAMES
    assert len(rows) > updates_at_restart + 1, f"{len(rows)} updates, {updates_at_restart} before the restart"
    assert all(int(r["planner/errors"]) == 0 for r in rows)
    assert sum(int(r["planner/calls"]) for r in rows[updates_at_restart:]) > 0

    # The restarted planner (same data dir) holds this run's traces, new decisions among them.
    runs = httpx.get(f"{planner.url}/v1/runs", timeout=30).raise_for_status().json()
    assert run_id in [r["run_id"] for r in runs]
    traces = all_traces(planner.url, run_id=run_id)
    assert traces and all(t["run_id"] == run_id for t in traces)
    after = [t for t in traces if t["ts"] >= restarted_wall]
    assert after, f"no decision of {run_id} traced after the restart ({len(traces)} before it)"
    assert len(traces) > len(after), "no decision of the run traced before the outage"
    assert traced_before <= {t["id"] for t in traces}, "decisions traced before the stop were lost"
    request_ids = [t["request_id"] for t in traces]
    assert None not in request_ids and len(set(request_ids)) == len(request_ids), "a decision recorded twice"
    planner.stop()
    check_stores(planner.data_dir)
