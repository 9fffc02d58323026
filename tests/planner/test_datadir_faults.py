"""Data-dir faults on a real `lgrl-planner serve`: a read-only data dir and a disk that fills up
while it serves. /v1/plan keeps answering, /readyz says which store fails and why, failures are
logged once per kind and counted, and after a restart nothing half-written is read back.

Read-only as root: root writes past permission bits, and running the planner as `nobody` is
not possible here (the interpreter lives under /root, mode 0700). So the planner's process keeps
uid 0 but gives up CAP_DAC_OVERRIDE and CAP_DAC_READ_SEARCH before it starts (prctl
PR_CAPBSET_DROP in preexec_fn; an exec then leaves them out of its capability sets): it is then
held to the data dir's mode 0o555 like any other user. Not as root, chmod alone does it.

A full disk: RLIMIT_FSIZE in the planner's process (SIGXFSZ ignored, so a write past the limit
fails with EFBIG instead of killing it) stops every file from growing past FSIZE_LIMIT; SQLite's
WAL files reach it after a few decisions, as they would reach the end of a full disk.
"""

from __future__ import annotations

import ctypes
import os
import re
import resource
import signal
import sqlite3
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import diskcache
import httpx
import pytest

from lgrl_shared.grammar import parse_subgoal
from lgrl_shared.schemas import PlanResponse, WorldState
from lgrl_trainer.planning.planner_process import PlannerProcess

from lgrl_planner.cache import CachedAnswer
from lgrl_planner.traces import Trace

FSIZE_LIMIT = 300_000  # bytes per file: room for the schema and a few decisions, not for 100
PR_CAPBSET_DROP = 24
CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH = 1, 2
_LIBC = ctypes.CDLL(None, use_errno=True)  # loaded here: preexec_fn runs between fork and exec


def _drop_root_file_powers() -> None:
    for cap in (CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH):
        if _LIBC.prctl(PR_CAPBSET_DROP, cap, 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), f"prctl(PR_CAPBSET_DROP, {cap}) failed")


def read_only(data_dir: Path) -> Callable[[], None] | None:
    """Make data_dir read-only to a planner started with the preexec_fn this returns."""
    data_dir.chmod(0o555)
    if os.geteuid() != 0:
        return None
    try:  # the same fault on a shell first: is this root able to give the capabilities up?
        probe = subprocess.run(["sh", "-c", f"touch '{data_dir}/probe'"], preexec_fn=_drop_root_file_powers, capture_output=True, check=False)
    except subprocess.SubprocessError as exc:
        pytest.skip(f"running as root and cannot drop CAP_DAC_OVERRIDE here ({exc}): no read-only dir to test")
    if probe.returncode == 0:
        pytest.skip("running as root and a 0o555 dir stays writable without CAP_DAC_OVERRIDE: no read-only dir to test")
    return _drop_root_file_powers


def file_size_limit() -> None:
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    _, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (FSIZE_LIMIT, hard))


def ask(c: httpx.Client, world: dict[str, Any], episode_id: str, run_id: str = "run-faults") -> PlanResponse:
    """One decision: it must answer 200 with a subgoal that parses and fits the world."""
    r = c.post("/v1/plan", json={"run_id": run_id, "episode_id": episode_id, "world": world, "history": []})
    assert r.status_code == 200, r.text
    answer = PlanResponse.model_validate(r.json())
    assert parse_subgoal(answer.subgoal.text, WorldState.model_validate(world)) == answer.subgoal
    return answer


def store_warnings(log: Path, store: str) -> list[str]:
    return [line for line in log.read_text().splitlines() if "WARNING" in line and f"{store} store:" in line]


def write_failures(c: httpx.Client) -> dict[str, float]:
    found = re.findall(r'^lgrl_planner_store_write_failures_total\{store="(\w+)"\} (\S+)$', c.get("/metrics").text, re.MULTILINE)
    return {store: float(n) for store, n in found}


def all_traces(c: httpx.Client) -> list[Trace]:
    """Every trace, newest first, page by page; each page must answer 200 and parse."""
    traces, cursor = [], None
    while True:
        r = c.get("/v1/traces", params={"limit": 25, **({"cursor": cursor} if cursor else {})})
        assert r.status_code == 200, r.text
        page = r.json()
        traces += [Trace.model_validate(t) for t in page["traces"]]
        cursor = page["next_cursor"]
        if cursor is None:
            return traces


def test_read_only_data_dir_answers_is_unready_and_recovers(tmp_path: Path, worlds: list[dict[str, Any]]) -> None:
    data, log = tmp_path / "data", tmp_path / "planner.log"
    data.mkdir()
    preexec = read_only(data)
    env = {"LGRL_PLANNER_STORE_RETRY_S": "0.3"}  # the cache tries to open its dir again this often
    try:
        with PlannerProcess(data, log_path=log, log_level="INFO", env=env, preexec_fn=preexec, ready_path="/healthz") as planner:
            with httpx.Client(base_url=planner.url, timeout=30.0) as c:
                ready = c.get("/readyz")
                assert ready.status_code == 503, ready.text
                checks = ready.json()["checks"]
                assert "cannot be opened" in checks["cache"] and "Permission denied" in checks["cache"], checks
                assert "cannot be opened" in checks["traces"] and "unable to open database file" in checks["traces"], checks
                assert sorted(ready.json()["reasons"]) == sorted(checks.values())

                first, second = ask(c, worlds[0], "ep-0"), ask(c, worlds[0], "ep-0")
                # Nothing could be stored: the first answer is the backend's, the second comes from
                # this process's memory tier (a hit, so cached: true), and the disk holds nothing.
                assert (first.cached, second.cached) == (False, True)
                assert second.subgoal == first.subgoal
                others = [ask(c, w, f"ep-{i}") for i, w in enumerate(worlds[1:21], start=1)]
                assert not any(a.cached for a in others)
                assert list(data.iterdir()) == []

                for path in ("/v1/traces", f"/v1/traces/{first.trace_id}", "/v1/runs"):
                    r = c.get(path)  # each read waits for the queued trace writes first
                    assert r.status_code == 503, (path, r.text)
                    assert r.json()["error"] == "trace store unavailable" and "unable to open database file" in r.json()["detail"]
                stats = c.get("/v1/cache/stats").json()  # waits for the cache's background writer
                assert stats["count"] == 0 and "Permission denied" in stats["disk_error"]
                # Counted per record: 21 answers the cache could not keep, 22 decisions untraced.
                assert write_failures(c) == {"cache": 21.0, "traces": 22.0}
                assert len(store_warnings(log, "cache")) == 1 and len(store_warnings(log, "traces")) == 1, log.read_text()

                data.chmod(0o755)  # the disk comes back: both stores open by themselves
                deadline = time.monotonic() + 15.0
                while (ready := c.get("/readyz")).status_code != 200:
                    assert time.monotonic() < deadline, ready.text
                    time.sleep(0.1)
                after = ask(c, worlds[30], "ep-after")
                assert not after.cached
                assert [t.id for t in all_traces(c)] == [after.trace_id]  # what was lost stays lost, whole
                assert c.get("/v1/cache/stats").json()["count"] == 1
            text = log.read_text()
            assert "cache store: writes succeed again (21 records" in text and "traces store: writes succeed again (22 records" in text
    finally:
        data.chmod(0o755)  # let pytest clean it up


def test_full_disk_keeps_answering_and_leaves_whole_records(tmp_path: Path, worlds: list[dict[str, Any]]) -> None:
    data = tmp_path / "data"
    with PlannerProcess(data, log_path=tmp_path / "full.log", log_level="INFO", preexec_fn=file_size_limit) as planner:
        with httpx.Client(base_url=planner.url, timeout=30.0) as c:
            before = [ask(c, worlds[0], "before-0"), ask(c, worlds[1], "before-1")]
            assert c.get("/v1/cache/stats").json()["count"] == 2  # on disk: stats waits for the writer
            key_b = c.get(f"/v1/traces/{before[1].trace_id}").json()["cache_key"]  # committed, likewise
            assert c.get("/readyz").status_code == 200

            answers = [ask(c, w, f"ep-{i}") for i, w in enumerate(worlds[2:], start=2)]  # past the limit
            ready = c.get("/readyz")
            assert ready.status_code == 503, ready.text
            checks = ready.json()["checks"]
            # EFBIG reads as SQLITE_IOERR_WRITE, or SQLITE_FULL when the write got partly through
            assert all(re.search("disk I/O error|database or disk is full", checks[s]) for s in ("cache", "traces")), checks
            failures = write_failures(c)
            assert failures["cache"] > 0 and failures["traces"] > 0, failures
        for store in ("cache", "traces"):  # a few kinds of failure at most, not one line per decision
            assert 1 <= len(store_warnings(planner.log_path, store)) <= 3, planner.log_path.read_text()

    # Stopped: what the fault left on disk is whole.
    with sqlite3.connect(data / "traces.sqlite3") as db:
        assert db.execute("PRAGMA integrity_check").fetchall() == [("ok",)]
    cache = diskcache.Cache(str(data / "cache"))
    assert cache.check() == []
    entries = {key: CachedAnswer.from_dict(cache[key]) for key in cache.iterkeys() if key.startswith("a:")}
    assert len(entries) >= 2
    # An entry that does not parse (another version's, or damage) is a miss, not a 500.
    cache["a:" + key_b] = {"subgoal": {"verb": "fly"}, "plan": [], "backend": "rule", "trace_id": "x"}
    cache.close()

    restarted = PlannerProcess(data, log_path=tmp_path / "restart.log", log_level="INFO")
    with restarted, httpx.Client(base_url=restarted.url, timeout=30.0) as c:
        traces = all_traces(c)
        ids = {t.id for t in traces}
        assert {a.trace_id for a in before} <= ids and len(ids) == len(traces) < 2 + len(answers)

        again = ask(c, worlds[0], "before-0-again")  # decided before the fault: a hit from disk
        assert again.cached and again.subgoal == before[0].subgoal
        assert c.get(f"/v1/traces/{again.trace_id}").json()["source_trace_id"] == before[0].trace_id

        fresh, hit = ask(c, worlds[1], "before-1-again"), ask(c, worlds[1], "before-1-third")
        assert (fresh.cached, hit.cached) == (False, True) and fresh.subgoal == before[1].subgoal
        assert c.get("/readyz").status_code == 200
    assert f"cache entry a:{key_b[:12]} does not parse" in restarted.log_path.read_text()
    cache = diskcache.Cache(str(data / "cache"))
    assert CachedAnswer.from_dict(cache["a:" + key_b]).subgoal == before[1].subgoal.model_dump(mode="json")
    cache.close()
