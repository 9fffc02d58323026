"""The planner's fast paths change no answer: the pure-ASGI plan routes against the FastAPI routes
they stand in for, the in-memory cache tier in front of diskcache, the background cache writer,
pre-encoded trace fields, the memo of descriptions and keys, and the grid's kept entry costs."""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path
from typing import Any

import httpx
import pytest

from lgrl_shared.grammar import make_subgoal
from lgrl_shared.schemas import Subgoal, WorldState

from lgrl_planner.app import create_app
from lgrl_planner.cache import AnswerCache, CachedAnswer
from lgrl_planner.navigation import GridModel
from lgrl_planner.plan_routes import PlanRoutes
from lgrl_planner.settings import Settings
from lgrl_planner.trace_codec import unpack
from lgrl_planner.traces import _COLUMNS, RawJSON, TraceRecord

Exchange = tuple[int, Any]


def _answer(trace_id: str = "t1") -> CachedAnswer:
    s = make_subgoal("pick_up", "key", "purple").model_dump(mode="json")
    d = make_subgoal("open", "door", "purple").model_dump(mode="json")
    return CachedAnswer(subgoal=s, plan=[s, d], backend="rule", model=None, trace_id=trace_id)


def _cache(path: Path, *, ttl_s: float | None = 60.0, memory_entries: int = 100) -> AnswerCache:
    return AnswerCache(path, ttl_s=ttl_s, size_limit_bytes=1 << 24, lease_s=5.0, poll_s=0.005, memory_entries=memory_entries)


# --- the cache's two tiers ------------------------------------------------------------------


def test_put_later_reaches_disk_for_another_process_and_a_restart(tmp_path: Path) -> None:
    a, b = _cache(tmp_path / "c"), _cache(tmp_path / "c")  # two processes' caches on one directory
    a.put_later("k", _answer())
    assert a.get("k") == _answer()  # at once, from memory
    a.flush()
    assert b.get("k") == _answer()  # from disk
    a.put_later("k2", _answer("t2"))
    a.close()  # closing writes what is queued
    again = _cache(tmp_path / "c")
    assert again.get("k2") == _answer("t2")
    b.close(), again.close()


def test_memory_tier_is_bounded_and_backed_by_disk(tmp_path: Path) -> None:
    cache = _cache(tmp_path / "c", memory_entries=2)
    for i in range(3):
        cache.put(f"k{i}", _answer(f"t{i}"))
    assert cache.stats().memory_entries == 2
    assert cache.get("k0") == _answer("t0")  # evicted from memory, read back from disk
    assert (cache.hits, cache.misses) == (1, 0)
    assert cache.get("nope") is None and cache.misses == 1
    cache.close()


def test_memory_tier_honours_the_ttl(tmp_path: Path) -> None:
    cache = _cache(tmp_path / "c", ttl_s=0.2)
    cache.put_later("k", _answer())
    assert cache.get("k") is not None
    time.sleep(0.3)
    assert cache.get("k") is None  # expired in memory and on disk alike
    cache.close()


def test_cached_answer_forms_are_those_of_its_dicts() -> None:
    answer = _answer()
    assert answer.subgoal_model == Subgoal.model_validate(answer.subgoal)
    assert list(answer.plan_models) == [Subgoal.model_validate(s) for s in answer.plan]
    assert json.loads(answer.subgoal_json) == answer.subgoal and json.loads(answer.plan_json) == answer.plan


def test_raw_json_fields_give_the_same_trace_body() -> None:
    answer = _answer()
    common: dict[str, Any] = {
        "id": "t", "ts": 1.0, "run_id": "r", "episode_id": "e", "env_id": "x", "step": 3, "backend": "rule",
        "cached": True, "valid": True, "latency_ms": 0.2, "world": '{"mission":"m"}', "description": "d",
        "cache_key": "k", "source_trace_id": "s",
    }  # fmt: skip
    for shared in ({}, {"planned_world": '{"mission":"m"}', "max_steps": 9}):  # context inline, and stored apart
        plain = TraceRecord(**common, **shared, parsed_subgoal=answer.subgoal, plan=answer.plan).row()
        spliced = TraceRecord(**common, **shared, parsed_subgoal=RawJSON(answer.subgoal_json), plan=RawJSON(answer.plan_json)).row()
        body = _COLUMNS.index("body")
        assert plain[:body] + plain[body + 1 :] == spliced[:body] + spliced[body + 1 :]
        assert json.loads(unpack(spliced[body])) == json.loads(unpack(plain[body]))


# --- the grid's kept entry costs -------------------------------------------------------------


@pytest.mark.parametrize("index", [3, 40, 77, 101])
def test_kept_entry_costs_follow_every_change_of_the_grid(worlds, index) -> None:
    grid = GridModel.from_world(WorldState.model_validate(worlds[index]))

    def fresh() -> list[list[int | None]]:
        return [[grid.entry_cost((x, y)) for x in range(grid.width)] for y in range(grid.height)]

    assert grid.entry_costs() == fresh()
    for pos, obj in sorted(grid.objects.items()):
        if obj.type == "door" and obj.state != "open":
            grid.open_door(pos)
        elif obj.type in ("key", "ball", "box"):
            grid.remove_object(pos)
        assert grid.entry_costs() == fresh()


# --- the pure-ASGI plan routes against the FastAPI routes -----------------------------------


def _apps(tmp_path: Path, **settings: Any) -> tuple[Any, Any]:
    """Two planners alike but for PlanRoutes: the first has it, the second answers through FastAPI."""
    fast = create_app(Settings(data_dir=tmp_path / "fast", log_level="WARNING", **settings))
    plain = create_app(Settings(data_dir=tmp_path / "plain", log_level="WARNING", **settings))
    plain.user_middleware = [m for m in plain.user_middleware if m.cls is not PlanRoutes]
    assert len(fast.user_middleware) == len(plain.user_middleware) + 1
    return fast, plain


async def _exchange(app: Any, calls: list[tuple[str, Any]]) -> list[Exchange]:
    """(status, body without trace ids and latencies) of each POST, in order, on a fresh app."""
    out: list[Exchange] = []
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://planner") as c:
            for path, payload in calls:
                content = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
                r = await c.post(path, content=content, headers={"content-type": "application/json"})
                assert r.headers["content-type"] == "application/json"
                assert int(r.headers["content-length"]) == len(r.content)
                out.append((r.status_code, _stable(r.json())))
            metrics = (await c.get("/metrics")).text
    requests = [line for line in metrics.splitlines() if line.startswith("lgrl_planner_http_requests_total{")]
    out.append((0, sorted(requests)))
    return out


def _stable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _stable(v) for k, v in value.items() if k not in ("trace_id", "latency_ms")}
    if isinstance(value, list):
        return [_stable(v) for v in value]
    return value


def test_plan_routes_answer_as_the_fastapi_routes_do(tmp_path: Path, worlds, body) -> None:
    bad_world = {**worlds[0], "agent": {**worlds[0]["agent"], "dir": "up"}}
    calls: list[tuple[str, Any]] = [
        ("/v1/plan", body(worlds[0])),  # a miss
        ("/v1/plan", body(worlds[0])),  # a hit
        ("/v1/plan", body(worlds[1], history=[make_subgoal("pick_up", "key", "green").model_dump(mode="json")])),
        ("/v1/plan", body(bad_world)),  # 422 naming the field
        ("/v1/plan", b"{not json"),
        ("/v1/plan", body(worlds[2], backend="gpt-17")),  # unknown backend
        ("/v1/plan/batch", {"requests": [body(worlds[i], episode_id=f"ep-{i}") for i in range(4)]}),
        ("/v1/plan/batch", {"requests": [body(worlds[0]), body(bad_world), "not an object", body(worlds[3])]}),
        ("/v1/plan/batch", {"requests": [body(worlds[4])] * 5}),  # every item valid, over max_batch
        ("/v1/plan/batch", {"requests": []}),
        ("/v1/plan/batch", {"requests": [body(worlds[4])], "x": 1}),
        ("/v1/plan/batch", b"[1, 2]"),
    ]
    fast, plain = _apps(tmp_path, max_batch=4)
    got_fast, got_plain = asyncio.run(_exchange(fast, calls)), asyncio.run(_exchange(plain, calls))
    assert got_fast == got_plain
    statuses = [status for status, _ in got_fast[:-1]]
    assert statuses == [200, 200, 200, 422, 422, 422, 200, 200, 422, 422, 422, 422]
    assert got_fast[1][1]["cached"] is True
    assert "send 1 to 4" in got_fast[8][1]["detail"]
    assert any('route="/v1/plan/batch"' in line for line in got_fast[-1][1])


def test_identical_concurrent_requests_to_a_local_chain_decide_once(tmp_path: Path, worlds, body) -> None:
    """The rule chain skips the cross-process lease, not the in-process single-flight."""
    app = create_app(Settings(data_dir=tmp_path / "data", log_level="WARNING"))

    async def main() -> list[dict[str, Any]]:
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://planner") as c:
                batch = {"requests": [body(worlds[7], episode_id=f"ep-{i}") for i in range(20)]}
                r = await c.post("/v1/plan/batch", json=batch)
                return r.json()["responses"]

    responses = asyncio.run(main())
    assert sum(1 for r in responses if not r["cached"]) == 1
    assert len({json.dumps(r["subgoal"]) for r in responses}) == 1
