"""The cache key, single-flight, and the one-backend-call guarantee on a real server."""

from __future__ import annotations

import asyncio
import json
import random
import time
from pathlib import Path
from typing import Any

import httpx
import pytest

from lgrl_shared.grammar import make_subgoal
from lgrl_shared.schemas import WorldState

from lgrl_planner.cache import AnswerCache, CachedAnswer, cache_key

IDENTITY = {"backend": "openai-compatible", "model": "m", "temperature": 0.0, "prompt_version": "v1"}
HISTORY = [make_subgoal("pick_up", "key", "green"), make_subgoal("open", "door", "green")]


def key_of(identity: dict, world: dict, description: str, history: list) -> str:
    return cache_key(identity, WorldState.model_validate(world), description, history)


def shuffled(value: Any, rng: random.Random) -> Any:
    """The same JSON value with every object's keys in a random order."""
    if isinstance(value, dict):
        items = list(value.items())
        rng.shuffle(items)
        return {k: shuffled(v, rng) for k, v in items}
    if isinstance(value, list):
        return [shuffled(v, rng) for v in value]
    return value


def mutations(world: dict) -> list[tuple[str, dict, dict, str, list]]:
    """(name, identity, world, description, history), each differing from the base in one input."""
    agent = world["agent"]
    base = (IDENTITY, world, "desc", HISTORY)
    out = [
        ("model", {**IDENTITY, "model": "m2"}, *base[1:]),
        ("temperature", {**IDENTITY, "temperature": 0.7}, *base[1:]),
        ("prompt_version", {**IDENTITY, "prompt_version": "v2"}, *base[1:]),
        ("backend", {**IDENTITY, "backend": "deepseek"}, *base[1:]),
        ("mission", IDENTITY, {**world, "mission": "go to the red ball"}, "desc", HISTORY),
        ("observability", IDENTITY, {**world, "observability": "partial" if world["observability"] == "full" else "full"}, "desc", HISTORY),
        ("description", IDENTITY, world, "desc.", HISTORY),
        ("agent pos", IDENTITY, {**world, "agent": {**agent, "pos": [agent["pos"][0] + 1, agent["pos"][1]]}}, "desc", HISTORY),
        ("agent dir", IDENTITY, {**world, "agent": {**agent, "dir": "north" if agent["dir"] != "north" else "south"}}, "desc", HISTORY),
        ("history shorter", IDENTITY, world, "desc", HISTORY[:1]),
        ("history order", IDENTITY, world, "desc", HISTORY[::-1]),
        ("history empty", IDENTITY, world, "desc", []),
    ]
    if world["objects"]:
        out.append(("objects", IDENTITY, {**world, "objects": world["objects"][:-1]}, "desc", HISTORY))
    return out


@pytest.mark.parametrize("index", [0, 7, 40, 95])
def test_changing_any_input_changes_the_key(worlds, index) -> None:
    world = worlds[index]
    base = key_of(IDENTITY, world, "desc", HISTORY)
    keys = {base}
    for name, *inputs in mutations(world):
        key = key_of(*inputs)
        assert key != base, f"changing {name} kept the key"
        keys.add(key)
    assert len(keys) == len(mutations(world)) + 1  # and all the changed keys differ from each other


@pytest.mark.parametrize("index", [0, 40])
def test_step_counters_do_not_change_the_key(worlds, index) -> None:
    """The same situation reached at another step plans the same, so it must hit."""
    world = worlds[index]
    later = {**world, "step": world["step"] + 17, "max_steps": world["max_steps"] * 2}
    assert key_of(IDENTITY, world, "desc", HISTORY) == key_of(IDENTITY, later, "desc", HISTORY)


@pytest.mark.parametrize("seed", range(5))
def test_reordering_json_keys_keeps_the_key(worlds, seed) -> None:
    rng = random.Random(seed)
    world = worlds[rng.randrange(len(worlds))]
    identity = {**IDENTITY, "extra": {"a": 1, "b": [1, {"c": 2, "d": 3}]}}
    base = key_of(identity, world, "desc", HISTORY)
    world_text = json.dumps(shuffled(world, rng))
    history = [shuffled(h.model_dump(mode="json"), rng) for h in HISTORY]
    from lgrl_shared.schemas import Subgoal

    again = cache_key(shuffled(identity, rng), WorldState.model_validate_json(world_text), "desc", [Subgoal.model_validate(h) for h in history])
    assert again == base


def _cache(path: Path) -> AnswerCache:
    return AnswerCache(path, ttl_s=60.0, size_limit_bytes=1 << 24, lease_s=5.0, poll_s=0.005)


def _answer(trace_id: str) -> CachedAnswer:
    s = make_subgoal("go_to", "door", "red").model_dump(mode="json")
    return CachedAnswer(subgoal=s, plan=[s], backend="slow", model=None, trace_id=trace_id)


def test_single_flight_shares_one_computation_within_and_across_caches(tmp_path: Path) -> None:
    """Two AnswerCache objects on one directory stand for two --workers processes: each has its
    own in-process futures, so only the diskcache lease can make them share."""
    a, b = _cache(tmp_path / "c"), _cache(tmp_path / "c")
    calls = 0

    async def compute() -> CachedAnswer:
        nonlocal calls
        calls += 1
        await asyncio.sleep(0.2)
        answer = _answer(f"t{calls}")
        a.put("k", answer)  # as the service does: the owner caches before it releases the lease
        return answer

    async def main() -> list[tuple[CachedAnswer | None, bool]]:
        deadline = time.monotonic() + 10
        return await asyncio.gather(*(c.single_flight("k", compute, deadline=deadline) for c in [a, b] * 25))

    results = asyncio.run(main())
    assert calls == 1
    assert {r[0].trace_id for r in results} == {"t1"}
    assert sum(1 for _, shared in results if not shared) == 1
    a.close(), b.close()


def test_single_flight_without_a_cacheable_answer_lets_each_caller_compute(tmp_path: Path) -> None:
    cache = _cache(tmp_path / "c")
    calls = 0

    async def compute() -> None:
        nonlocal calls
        calls += 1
        await asyncio.sleep(0.05)
        return None

    async def main() -> list:
        deadline = time.monotonic() + 10
        return await asyncio.gather(*(cache.single_flight("k", compute, deadline=deadline) for _ in range(3)))

    assert asyncio.run(main()) == [(None, False)] * 3
    assert calls == 3
    cache.close()


async def _concurrent_plans(url: str, body: dict, n: int) -> list[dict]:
    limits = httpx.Limits(max_connections=n)
    async with httpx.AsyncClient(base_url=url, timeout=60.0, limits=limits) as client:
        responses = await asyncio.gather(*(client.post("/v1/plan", json=body) for _ in range(n)))
    assert all(r.status_code == 200 for r in responses), [r.text for r in responses if r.status_code != 200]
    return [r.json() for r in responses]


@pytest.mark.parametrize("workers", [1, 2])
def test_fifty_identical_requests_make_one_backend_call(start_planner, scripted_llm, answer_for, worlds, body, workers) -> None:
    world = worlds[0]
    llm = scripted_llm(answer_for(world), delay_s=0.5)
    server = start_planner(
        args=["--backend", "openai-compatible", "--workers", str(workers)],
        env={"LGRL_PLANNER_COMPAT_BASE_URL": llm.url, "LGRL_PLANNER_MAX_RETRIES": "0"},
    )
    if workers > 1:  # make sure both workers are up, so requests really spread over processes
        time.sleep(1.0)
    results = asyncio.run(_concurrent_plans(server.url, body(world, run_id="run-sf"), 50))
    assert llm.calls == 1
    assert {r["backend"] for r in results} == {"openai-compatible"}
    assert sum(1 for r in results if not r["cached"]) == 1
    assert len({r["subgoal"]["text"] for r in results}) == 1
    with server.client() as c:  # every one of the 50 decisions is traced, one of them with the prompt
        traces = c.get("/v1/traces", params={"run_id": "run-sf", "limit": 100}).json()["traces"]
    assert len(traces) == 50
    owner = [t for t in traces if not t["cached"]]
    assert len(owner) == 1 and owner[0]["prompt"] and owner[0]["raw_completion"] == answer_for(world)
    assert owner[0]["prompt_tokens"] == 100


def test_a_different_history_misses(start_planner, worlds, body) -> None:
    server = start_planner()
    world = worlds[0]
    done = make_subgoal("pick_up", "key", "green").model_dump(mode="json")
    with server.client() as c:
        first = c.post("/v1/plan", json=body(world)).json()
        other = c.post("/v1/plan", json=body(world, history=[done])).json()
        same = c.post("/v1/plan", json=body(world)).json()
    assert (first["cached"], other["cached"], same["cached"]) == (False, False, True)
