"""Planner replicas on one Redis and one Postgres, real servers on loopback (store_servers.py):
what one replica decided is a hit on the other, traces of both read from either, identical misses
across replicas make one backend call, and the stores' faults (stopped, restarted, slow) leave
/v1/plan answering while /readyz names the store that is down. Passwords never show."""

from __future__ import annotations

import asyncio
import itertools
import re
import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest

from store_servers import PG_PASSWORD, REDIS_PASSWORD, PostgresServer, RedisServer  # tests/planner helper

FAST_FAULTS = {"LGRL_PLANNER_STORE_TIMEOUT_S": "0.3", "LGRL_PLANNER_STORE_RETRY_S": "0.5"}
_db_numbers = itertools.count(1)


@pytest.fixture(scope="module")
def redis_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RedisServer]:
    server = RedisServer(tmp_path_factory.mktemp("redis")).start()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def pg_server() -> Iterator[PostgresServer]:
    server = PostgresServer().start()
    yield server
    server.destroy()


@pytest.fixture
def store_env(redis_server: RedisServer, pg_server: PostgresServer) -> dict[str, str]:
    """Store URLs of this test's own Redis database and Postgres database (so tests share nothing)."""
    n = next(_db_numbers)
    pg_server.admin(f"CREATE DATABASE lgrl_{n} OWNER lgrl")
    return {
        "LGRL_PLANNER_CACHE_URL": redis_server.url.rsplit("/", 1)[0] + f"/{n % 16}",
        "LGRL_PLANNER_TRACE_URL": pg_server.url.rsplit("/", 1)[0] + f"/lgrl_{n}",
        **FAST_FAULTS,
    }


def _replicas(start_planner: Any, env: dict[str, str], args: list[str] | None = None, n: int = 2) -> list[Any]:
    return [start_planner(args=args, env=env, name=f"replica-{i}") for i in range(n)]


def _no_secret(*texts: str) -> None:
    for text in texts:
        assert REDIS_PASSWORD not in text and PG_PASSWORD not in text


def _wait(predicate: Any, timeout_s: float, what: str) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if value := predicate():
            return value
        time.sleep(0.1)
    raise AssertionError(f"{what} within {timeout_s}s")


def _ready(url: str) -> httpx.Response:
    return httpx.get(url + "/readyz", timeout=10.0)


def test_a_decision_on_one_replica_is_a_hit_on_the_other_and_traces_read_from_either(start_planner, store_env, worlds, body) -> None:
    a, b = _replicas(start_planner, store_env)
    with a.client() as ca, b.client() as cb:
        first = ca.post("/v1/plan", json=body(worlds[0], run_id="run-x")).json()
        again = cb.post("/v1/plan", json=body(worlds[0], run_id="run-x", episode_id="ep-1")).json()
        assert (first["cached"], again["cached"]) == (False, True)
        assert again["subgoal"] == first["subgoal"]
        # A retry of one request (same request_id) on the other replica is stored once.
        retry = body(worlds[1], run_id="run-x", episode_id="ep-2", request_id="req-7")
        ids = {ca.post("/v1/plan", json=retry).json()["trace_id"], cb.post("/v1/plan", json=retry).json()["trace_id"]}
        assert len(ids) == 1
        for client in (ca, cb):
            # Another replica's trace shows once its own writer has committed it (milliseconds).
            page = _wait(lambda: len(p := client.get("/v1/traces", params={"run_id": "run-x", "limit": 10}).json()["traces"]) == 3 and p,
                         5, "three traces of run-x")
            assert len({t["id"] for t in page}) == 3
            hit = client.get(f"/v1/traces/{again['trace_id']}").json()
            # The hit's world and description come from the context the computing decision stored.
            assert hit["world"] == worlds[0] and hit["source_trace_id"] == first["trace_id"] and hit["cached"]
            assert client.get(f"/v1/traces/{first['trace_id']}").json()["description"] == hit["description"]
            assert [r["decisions"] for r in client.get("/v1/runs").json() if r["run_id"] == "run-x"] == [3]
            hits = client.get("/v1/traces", params={"run_id": "run-x", "cached": "true"}).json()["traces"]
            assert again["trace_id"] in {t["id"] for t in hits} and all(t["cached"] for t in hits)
        stats = cb.get("/v1/cache/stats").json()
        assert stats["count"] >= 2 and "***" in stats["directory"]
        ready = [ca.get("/readyz").text, cb.get("/readyz").text]
    _no_secret(a.log(), b.log(), *ready, str(page), str(stats))


def test_the_redis_cache_keeps_its_ttl_and_its_entry_bound(start_planner, store_env, worlds, body) -> None:
    env = {**store_env, "LGRL_PLANNER_CACHE_MAX_ENTRIES": "8", "LGRL_PLANNER_CACHE_TTL_S": "1.5"}
    a, b = _replicas(start_planner, env)
    with a.client() as ca, b.client() as cb:
        assert ca.post("/v1/plan", json=body(worlds[60])).json()["cached"] is False
        time.sleep(2.0)  # past the TTL: the other replica, which never held it in memory, misses
        assert cb.post("/v1/plan", json=body(worlds[60], episode_id="later")).json()["cached"] is False
        for i in range(61, 91):
            ca.post("/v1/plan", json=body(worlds[i]))
        count = _wait(lambda: (n := ca.get("/v1/cache/stats").json()["count"]) <= 8 + 2 and n, 5, "the oldest answers evicted")
    assert count >= 1


async def _spread(urls: list[str], payload: dict, n: int) -> list[dict]:
    async with httpx.AsyncClient(timeout=60.0, limits=httpx.Limits(max_connections=n)) as client:
        responses = await asyncio.gather(*(client.post(urls[i % len(urls)] + "/v1/plan", json=payload) for i in range(n)))
    assert all(r.status_code == 200 for r in responses), [r.text for r in responses if r.status_code != 200]
    return [r.json() for r in responses]


def test_fifty_identical_misses_across_two_replicas_call_the_llm_once(start_planner, store_env, scripted_llm, answer_for, worlds, body) -> None:
    world = worlds[3]
    llm = scripted_llm(answer_for(world), delay_s=0.5)
    env = {**store_env, "LGRL_PLANNER_COMPAT_BASE_URL": llm.url, "LGRL_PLANNER_MAX_RETRIES": "0"}
    a, b = _replicas(start_planner, env, args=["--backend", "openai-compatible"])
    results = asyncio.run(_spread([a.url, b.url], body(world, run_id="run-sf"), 50))
    assert llm.calls == 1
    assert sum(not r["cached"] for r in results) == 1 and len({r["subgoal"]["text"] for r in results}) == 1
    with b.client() as c:
        traces = c.get("/v1/traces", params={"run_id": "run-sf", "limit": 100}).json()["traces"]
    assert len(traces) == 50 and sum(bool(t["prompt"]) for t in traces) == 1


def test_redis_stopped_slow_and_back(start_planner, store_env, redis_server, worlds, body) -> None:
    (a,) = _replicas(start_planner, store_env, n=1)
    with a.client() as c:
        assert c.post("/v1/plan", json=body(worlds[5])).json()["cached"] is False
        redis_server.stop()
        t0 = time.monotonic()
        down = [c.post("/v1/plan", json=body(worlds[i])) for i in range(6, 12)]  # misses go to the backend
        assert all(r.status_code == 200 for r in down) and time.monotonic() - t0 < 5
        ready = _ready(a.url)
        assert ready.status_code == 503 and ready.json()["checks"]["traces"] == "ok"
        assert "Redis" in ready.json()["checks"]["cache"]
        redis_server.start()
        _wait(lambda: _ready(a.url).status_code == 200, 10, "ready again once Redis is back")
        c.post("/v1/plan", json=body(worlds[40]))
        _wait(lambda: c.post("/v1/plan", json=body(worlds[40], episode_id="e2")).json()["cached"], 5, "cached in Redis again")

        redis_server.pause()  # slow: the socket stays open and nothing answers
        try:
            t0 = time.monotonic()
            slow = [c.post("/v1/plan", json=body(worlds[i], episode_id="slow")) for i in range(50, 56)]
            assert all(r.status_code == 200 for r in slow) and time.monotonic() - t0 < 5
            assert _ready(a.url).status_code == 503
        finally:
            redis_server.resume()
        _wait(lambda: _ready(a.url).status_code == 200, 10, "ready again once Redis answers")
        traced = {t["id"] for t in c.get("/v1/traces", params={"limit": 100}).json()["traces"]}
    assert {r.json()["trace_id"] for r in down + slow} <= traced
    _no_secret(a.log(), ready.text)


def _trace_ids(pg: PostgresServer, db_url: str) -> list[str]:
    import psycopg

    with psycopg.connect(db_url, autocommit=True) as conn:
        return [r[0] for r in conn.execute("SELECT id FROM traces")]


def test_postgres_stopped_then_back_writes_what_was_kept_once(start_planner, store_env, pg_server, worlds, body) -> None:
    env = {**store_env, "LGRL_PLANNER_TRACE_BACKLOG_MAX_RECORDS": "10"}
    (a,) = _replicas(start_planner, env, n=1)
    url = env["LGRL_PLANNER_TRACE_URL"]
    with a.client() as c:
        before = [c.post("/v1/plan", json=body(worlds[i], run_id="pg")).json()["trace_id"] for i in range(3)]
        assert len(c.get("/v1/traces", params={"run_id": "pg"}).json()["traces"]) == 3  # a read waits for their commit
        pg_server.stop()
        t0 = time.monotonic()
        during = [c.post("/v1/plan", json=body(worlds[i], run_id="pg")) for i in range(3, 18)]
        assert all(r.status_code == 200 for r in during) and time.monotonic() - t0 < 10
        ready = _ready(a.url)
        assert ready.status_code == 503 and "trace store" in ready.json()["checks"]["traces"] and ready.json()["checks"]["cache"] == "ok"
        assert c.get("/v1/traces").status_code == 503
        pg_server.start()
        ids = _wait(lambda: (found := _trace_ids(pg_server, url)) and len(found) >= 13 and found, 15, "the kept traces written")
        _wait(lambda: _ready(a.url).status_code == 200, 10, "ready again once Postgres is back")
        metrics = c.get("/metrics").text
    # 15 decisions while down, 10 kept (the newest), 5 counted lost; none written twice.
    kept = [r.json()["trace_id"] for r in during][-10:]
    assert sorted(ids) == sorted(before + kept) and len(set(ids)) == len(ids)
    assert re.search(r'lgrl_planner_store_write_failures_total\{store="traces"\} 5\.0', metrics), metrics[-2000:]
    _no_secret(a.log(), ready.text)


def test_postgres_slow_keeps_plans_answering(start_planner, store_env, pg_server, worlds, body) -> None:
    import psycopg

    (a,) = _replicas(start_planner, store_env, n=1)
    url = store_env["LGRL_PLANNER_TRACE_URL"]
    with a.client() as c:
        c.post("/v1/plan", json=body(worlds[0], run_id="slow"))
        with psycopg.connect(url) as blocker:  # holds the table locked: every write waits, then times out
            blocker.execute("LOCK TABLE traces IN ACCESS EXCLUSIVE MODE")
            t0 = time.monotonic()
            during = [c.post("/v1/plan", json=body(worlds[i], run_id="slow")) for i in range(1, 9)]
            assert all(r.status_code == 200 for r in during) and time.monotonic() - t0 < 10
            ready = _wait(lambda: (r := _ready(a.url)).status_code == 503 and r, 10, "readyz names the slow trace store")
            assert "trace store" in ready.json()["checks"]["traces"]
            blocker.rollback()
        ids = _wait(lambda: (found := _trace_ids(pg_server, url)) and len(found) == 9 and found, 15, "traces written after the lock")
    assert len(set(ids)) == 9


@pytest.mark.parametrize("key", ["ab" * 32, "k1", "x" * 31, "x" * 32, "é" * 20])
def test_a_context_key_is_stored_compactly_and_read_back_as_it_was(key: str) -> None:
    from lgrl_planner.stores.postgres_traces import key_bytes, key_text

    raw = key_bytes(key)
    assert key_text(raw) == key and (len(raw) == 32) == (key == "ab" * 32)
