"""The trace store: writes, filters, cursors, retention, restarts, and /readyz when it breaks."""

from __future__ import annotations

import asyncio
import json
import sqlite3
import time
from pathlib import Path

import httpx
import pytest

from lgrl_planner.app import create_app
from lgrl_planner.settings import Settings
from lgrl_planner.traces import CONTEXT_MARGIN_S, CursorError, TraceRecord, TraceStore


def record(i: int, *, run_id: str = "r", ts: float = 1000.0, cached: bool = False) -> TraceRecord:
    return TraceRecord(
        id=f"t{i}", ts=ts + i, run_id=run_id, episode_id=f"e{i % 3}", env_id="MiniGrid-Empty-5x5-v0", step=i,
        backend="rule", cached=cached, valid=True, latency_ms=0.5, world={"mission": "get to the goal", "i": i},
        description=f"d{i}", subgoal="go to the goal", errors=["x"] if i == 2 else [],
    )  # fmt: skip


def test_records_round_trip_and_survive_a_reopen(tmp_path: Path) -> None:
    store = TraceStore(tmp_path / "t.sqlite3")
    store.add([record(i) for i in range(5)]).result(timeout=10)
    got = store.get("t2")
    assert got is not None and got.world == {"mission": "get to the goal", "i": 2} and got.errors == ["x"]
    assert got.description == "d2" and got.step == 2 and got.cached is False
    store.close()
    again = TraceStore(tmp_path / "t.sqlite3")
    assert again.count() == 5 and again.get("t4").description == "d4"
    assert again.get("missing") is None
    again.close()


def test_filters_and_cursor_pages_cover_everything_once(tmp_path: Path) -> None:
    store = TraceStore(tmp_path / "t.sqlite3")
    store.add([record(i, run_id="a" if i % 2 else "b", cached=i % 5 == 0) for i in range(23)]).result(timeout=10)
    ids, cursor = [], None
    while True:
        page = store.list(run_id="a", limit=4, cursor=cursor)
        ids += [t.id for t in page.traces]
        if page.next_cursor is None:
            break
        cursor = page.next_cursor
    assert ids == [f"t{i}" for i in range(21, 0, -2)]
    assert [t.id for t in store.list(cached=True, limit=50).traces] == ["t20", "t15", "t10", "t5", "t0"]
    assert {t.episode_id for t in store.list(run_id="b", episode_id="e1", limit=50).traces} == {"e1"}
    with pytest.raises(CursorError):
        store.list(cursor="bm90IGEgY3Vyc29y")
    runs = {r.run_id: r for r in store.runs()}
    assert (runs["a"].decisions, runs["b"].decisions, runs["b"].cached) == (11, 12, 3)
    store.close()


def test_retention_drops_old_and_excess_rows(tmp_path: Path) -> None:
    store = TraceStore(tmp_path / "t.sqlite3", max_rows=10, max_age_s=100.0)
    store.add([record(i, ts=1000.0) for i in range(30)]).result(timeout=10)  # ts 1000..1029
    # older than 1015: t0..t14 (15), then beyond the newest 10: t15..t19 (5)
    assert store.enforce_retention(now=1115.0) == 20
    assert store.enforce_retention(now=1115.0) == 0
    assert [t.id for t in store.list(limit=50).traces] == [f"t{i}" for i in range(29, 19, -1)]
    store.close()


def test_concurrent_writers_share_commits(tmp_path: Path) -> None:
    store = TraceStore(tmp_path / "t.sqlite3")
    futures = [store.add([record(i * 10 + j) for j in range(10)]) for i in range(50)]
    assert sum(f.result(timeout=10) for f in futures) == 500
    assert store.count() == 500
    store.close()


def test_readyz_is_503_with_the_reason_when_the_store_is_closed(tmp_path: Path) -> None:
    app = create_app(Settings(data_dir=tmp_path / "data", log_level="WARNING"))

    async def main() -> tuple[int, dict, int, dict]:
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://planner") as c:
                ok = await c.get("/readyz")
                app.state.service.traces.close()
                broken = await c.get("/readyz")
                return ok.status_code, ok.json(), broken.status_code, broken.json()

    ok_status, ok_body, status, payload = asyncio.run(main())
    assert ok_status == 200 and ok_body["status"] == "ready"
    assert status == 503 and payload["reasons"] == ["trace writer is not running"]


def test_pending_counts_what_the_writer_is_behind_by(tmp_path: Path) -> None:
    """The service applies backpressure past trace_queue_max_records; the count must go back to 0."""
    store = TraceStore(tmp_path / "t.sqlite3")
    futures = [store.add([record(i * 10 + k) for k in range(10)]) for i in range(50)]
    assert 0 <= store.pending <= 500  # the writer may have caught up already
    for f in futures:
        f.result(timeout=30)
    store.flush()
    assert store.pending == 0 and store.count() == 500
    store.close()


# --- layout 2: contexts stored once, bodies compressed; layout 1 files still read ----------------

_V1_SCHEMA = """CREATE TABLE traces (seq INTEGER PRIMARY KEY AUTOINCREMENT, id TEXT NOT NULL UNIQUE, ts REAL NOT NULL,
run_id TEXT NOT NULL, episode_id TEXT NOT NULL, env_id TEXT NOT NULL, step INTEGER NOT NULL, backend TEXT NOT NULL,
model TEXT, cached INTEGER NOT NULL, valid INTEGER NOT NULL, subgoal TEXT, latency_ms REAL NOT NULL,
prompt_tokens INTEGER NOT NULL, completion_tokens INTEGER NOT NULL, retries INTEGER NOT NULL, prompt_version TEXT,
body TEXT NOT NULL)"""


def shared(i: int, key: str, *, cached: bool, step: int) -> TraceRecord:
    """A record as the service makes it: its world less step counters is the context of `key`."""
    world = {"env_id": "E", "mission": "m", "step": step, "max_steps": 50, "observability": "full", "width": 5, "height": 5,
             "agent": {"pos": [1, 1], "dir": "east", "carrying": None}, "objects": [], "cells": None}  # fmt: skip
    planned = json.dumps({k: v for k, v in world.items() if k not in ("step", "max_steps")}, separators=(",", ":"))
    return TraceRecord(id=f"s{i}", ts=1000.0 + i, run_id="r", episode_id="e", env_id="E", step=step, backend="rule",
                       cached=cached, valid=True, latency_ms=0.1, world=json.dumps(world), description=f"desc {key}",
                       cache_key=key, planned_world=planned, max_steps=50, source_trace_id="s0" if cached else None)  # fmt: skip


def test_a_context_is_stored_once_and_every_decision_under_its_key_reads_it_back(tmp_path: Path) -> None:
    store = TraceStore(tmp_path / "t.sqlite3")
    store.add([shared(0, "k1", cached=False, step=0), shared(1, "k1", cached=True, step=7), shared(2, "k2", cached=False, step=3)])
    hit = store.get("s1")
    assert hit.world["step"] == 7 and hit.world["max_steps"] == 50 and list(hit.world)[:4] == ["env_id", "mission", "step", "max_steps"]
    assert hit.description == "desc k1" and hit.cache_key == "k1" and hit.source_trace_id == "s0"
    store.close()
    conn = sqlite3.connect(tmp_path / "t.sqlite3")
    assert conn.execute("SELECT COUNT(*) FROM contexts").fetchone()[0] == 2
    assert conn.execute("PRAGMA user_version").fetchone()[0] == 2
    assert all(isinstance(b, bytes) and b.startswith(b"z1") for (b,) in conn.execute("SELECT body FROM traces"))


def test_a_layout_1_file_is_migrated_and_its_rows_read_as_before(tmp_path: Path) -> None:
    path = tmp_path / "t.sqlite3"
    conn = sqlite3.connect(path)
    conn.execute(_V1_SCHEMA)
    body = {"world": {"mission": "old"}, "description": "old d", "prompt": None, "raw_completion": None, "reasoning": None,
            "parsed_subgoal": None, "plan": [], "validation": "ok", "errors": [], "fallbacks": [], "attempts": [],
            "cache_key": "ok1", "source_trace_id": None, "request_id": None}  # fmt: skip
    conn.execute("INSERT INTO traces (id, ts, run_id, episode_id, env_id, step, backend, model, cached, valid, subgoal, latency_ms,"
                 " prompt_tokens, completion_tokens, retries, prompt_version, body) VALUES ('old', 1.0, 'r', 'e', 'E', 4, 'rule',"
                 " NULL, 0, 1, 'x', 0.1, 0, 0, 0, 'v1', ?)", (json.dumps(body),))  # fmt: skip
    conn.commit()
    conn.close()
    store = TraceStore(path)
    store.add([shared(0, "k1", cached=False, step=0)])
    old = store.get("old")
    assert old.world == {"mission": "old"} and old.description == "old d" and old.cache_key == "ok1" and old.step == 4
    assert [t.id for t in store.list(limit=5).traces] == ["s0", "old"]
    store.close()


def test_retention_drops_contexts_no_decision_uses_any_more(tmp_path: Path) -> None:
    store = TraceStore(tmp_path / "t.sqlite3", max_rows=1)
    store.add([shared(0, "k1", cached=False, step=0), shared(1, "k2", cached=False, step=1)]).result(timeout=10)
    assert store.enforce_retention(now=time.time() + CONTEXT_MARGIN_S + 10) == 1  # contexts are stamped when written
    conn = sqlite3.connect(tmp_path / "t.sqlite3")
    assert [k for (k,) in conn.execute("SELECT key FROM contexts")] == ["k2"]
    store.add([shared(2, "k1", cached=True, step=5)]).result(timeout=10)  # the writer stores k1 again
    assert store.get("s2").description == "desc k1"
    store.close()
