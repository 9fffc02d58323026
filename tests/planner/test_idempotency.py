"""A decision retried with the same request_id is recorded once (issue 8: "no decision is
recorded twice"), on a real planner over loopback, through both plan routes and a SIGKILL."""

from __future__ import annotations

import signal
import sqlite3
from typing import Any

import pytest


def _traces(client, run_id: str) -> list[dict[str, Any]]:
    page = client.get("/v1/traces", params={"run_id": run_id, "limit": 500}).raise_for_status().json()
    assert page["next_cursor"] is None
    return page["traces"]


@pytest.mark.parametrize("route", ["/v1/plan", "/v1/plan/batch"])
def test_a_retried_request_id_keeps_one_trace(planner, worlds, body, route: str) -> None:
    run_id = f"idem-{route.rsplit('/', 1)[-1]}"
    items = [body(w, run_id=run_id, episode_id=f"e{i}", request_id=f"q{i}") for i, w in enumerate(worlds[:3])]
    with planner.client() as client:

        def send() -> list[dict[str, Any]]:
            if route == "/v1/plan":
                return [client.post(route, json=item).raise_for_status().json() for item in items]
            return client.post(route, json={"requests": items}).raise_for_status().json()["responses"]

        first, retry = send(), send()
        assert [r["trace_id"] for r in first] == [r["trace_id"] for r in retry]
        assert all(r["cached"] for r in retry)  # the retry is answered, from the cache
        traces = _traces(client, run_id)
        assert sorted(t["id"] for t in traces) == sorted(r["trace_id"] for r in first)
        assert sorted(t["request_id"] for t in traces) == ["q0", "q1", "q2"]
        # The record kept is the first attempt's (a miss, or a hit of an earlier test), not the retry's.
        first_cached = {r["trace_id"]: r["cached"] for r in first}
        assert all(t["cached"] == first_cached[t["id"]] for t in traces)
        assert any(not r["cached"] for r in first) or route == "/v1/plan/batch"


def test_the_same_request_id_in_two_runs_is_two_decisions(planner, worlds, body) -> None:
    with planner.client() as client:
        a = client.post("/v1/plan", json=body(worlds[0], run_id="idem-a", request_id="q1")).raise_for_status().json()
        b = client.post("/v1/plan", json=body(worlds[0], run_id="idem-b", request_id="q1")).raise_for_status().json()
        plain = [client.post("/v1/plan", json=body(worlds[0], run_id="idem-c")).raise_for_status().json() for _ in range(2)]
    assert a["trace_id"] != b["trace_id"]
    assert plain[0]["trace_id"] != plain[1]["trace_id"]  # without a request_id every call is its own decision


@pytest.mark.parametrize("bad", ["", "has space", "x" * 129])
def test_a_malformed_request_id_is_a_422_naming_it(planner, worlds, body, bad: str) -> None:
    with planner.client() as client:
        r = client.post("/v1/plan", json=body(worlds[0], request_id=bad))
    assert r.status_code == 422
    assert "request_id" in r.text


def test_retry_after_sigkill_records_each_decision_once(start_planner, worlds, body) -> None:
    """The planner is killed with SIGKILL right after answering; the client resends everything
    (it cannot know what was committed); afterwards each request_id has exactly one trace and the
    database passes SQLite's integrity check."""
    server = start_planner()
    run_id = "idem-kill"
    items = [body(w, run_id=run_id, episode_id=f"e{i}", request_id=f"q{i}") for i, w in enumerate(worlds[:20])]
    with server.client() as client:
        first = client.post("/v1/plan/batch", json={"requests": items}).raise_for_status().json()["responses"]
    server.proc.send_signal(signal.SIGKILL)
    server.proc.wait(timeout=10)
    server.proc = None
    server.start()
    with server.client() as client:
        retry = client.post("/v1/plan/batch", json={"requests": items}).raise_for_status().json()["responses"]
        traces = _traces(client, run_id)
    assert [r.get("trace_id") for r in first] == [r.get("trace_id") for r in retry]
    ids = [t["request_id"] for t in traces]
    assert sorted(ids) == sorted(f"q{i}" for i in range(20)), "every decision once: none lost, none twice"
    server.stop()
    db = next(server.data_dir.rglob("*.sqlite3"))
    with sqlite3.connect(db) as conn:
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
