"""Every route of the planner API against a real server on 127.0.0.1 (rule backend)."""

from __future__ import annotations

import re

import pytest

from lgrl_shared.grammar import parse_subgoal
from lgrl_shared.schemas import BatchPlanResponse, PlanError, PlanResponse, WorldState


def test_plan_answers_a_valid_subgoal_then_hits_the_cache(planner, worlds, body) -> None:
    world = worlds[3]
    with planner.client() as c:
        first = c.post("/v1/plan", json=body(world, run_id="run-plan"))
        second = c.post("/v1/plan", json=body(world, run_id="run-plan"))
    assert first.status_code == 200 and second.status_code == 200
    a, b = PlanResponse.model_validate(first.json()), PlanResponse.model_validate(second.json())
    assert (a.cached, b.cached) == (False, True)
    assert a.backend == b.backend == "rule"
    assert a.subgoal == b.subgoal == a.plan[0]
    assert parse_subgoal(a.subgoal.text, WorldState.model_validate(world)) == a.subgoal
    assert a.trace_id != b.trace_id


@pytest.mark.parametrize("n", [1, 7])
def test_batch_answers_in_order(planner, worlds, body, n) -> None:
    items = [body(worlds[i], run_id="run-batch", episode_id=f"ep-{i}") for i in range(n)]
    with planner.client() as c:
        batch = c.post("/v1/plan/batch", json={"requests": items})
        singles = [c.post("/v1/plan", json=item).json() for item in items]
    assert batch.status_code == 200
    responses = BatchPlanResponse.model_validate(batch.json()).responses
    assert [r.subgoal.text for r in responses] == [s["subgoal"]["text"] for s in singles]


def test_one_bad_item_gets_its_own_error(planner, worlds, body) -> None:
    bad_world = {**worlds[0], "agent": {**worlds[0]["agent"], "dir": "up"}}
    items = [body(worlds[0]), body(bad_world), "not an object", body(worlds[1])]
    with planner.client() as c:
        r = c.post("/v1/plan/batch", json={"requests": items})
    assert r.status_code == 200
    out = r.json()["responses"]
    assert len(out) == 4
    assert "subgoal" in out[0] and "subgoal" in out[3]
    assert out[1]["status"] == 422 and out[2]["status"] == 422
    assert ["requests", 1, "world", "agent", "dir"] in [e["loc"] for e in out[1]["detail"]]
    assert PlanError.model_validate(out[2]).error == "invalid plan request at requests[2]"


@pytest.mark.parametrize(
    ("payload", "fragment"),
    [({"requests": []}, "1 to"), ({"items": []}, "requests"), ({"requests": [], "x": 1}, "unknown fields")],
)
def test_malformed_batch_is_422_with_a_reason(planner, payload, fragment) -> None:
    with planner.client() as c:
        r = c.post("/v1/plan/batch", json=payload)
    assert r.status_code == 422
    assert fragment in r.json()["detail"]


def test_unknown_backend_is_422(planner, worlds, body) -> None:
    with planner.client() as c:
        r = c.post("/v1/plan", json=body(worlds[0], backend="gpt-17"))
    assert r.status_code == 422
    assert "gpt-17" in r.json()["detail"]


def test_traces_filters_and_cursor_pagination(start_planner, worlds, body) -> None:
    server = start_planner()
    with server.client() as c:
        for i in range(5):
            c.post("/v1/plan", json=body(worlds[i], run_id="run-x", episode_id=f"ep-{i % 2}"))
        c.post("/v1/plan", json=body(worlds[0], run_id="run-x", episode_id="ep-0"))  # a hit
        c.post("/v1/plan", json=body(worlds[9], run_id="run-y", episode_id="ep-0"))

        all_x = c.get("/v1/traces", params={"run_id": "run-x", "limit": 500}).json()
        assert len(all_x["traces"]) == 6 and all_x["next_cursor"] is None
        seen, cursor = [], None
        while True:
            page = c.get("/v1/traces", params={"run_id": "run-x", "limit": 4, **({"cursor": cursor} if cursor else {})}).json()
            seen += [t["id"] for t in page["traces"]]
            cursor = page["next_cursor"]
            if cursor is None:
                break
        assert seen == [t["id"] for t in all_x["traces"]]  # newest first, no gaps, no repeats

        ep0 = c.get("/v1/traces", params={"run_id": "run-x", "episode_id": "ep-0"}).json()["traces"]
        assert len(ep0) == 4 and {t["episode_id"] for t in ep0} == {"ep-0"}
        hits = c.get("/v1/traces", params={"cached": "true"}).json()["traces"]
        assert len(hits) == 1 and hits[0]["source_trace_id"] in {t["id"] for t in all_x["traces"]}
        assert len(c.get("/v1/traces", params={"backend": "rule"}).json()["traces"]) == 7
        assert c.get("/v1/traces", params={"backend": "openai"}).json()["traces"] == []
        assert c.get("/v1/traces", params={"cursor": "garbage!"}).status_code == 422
        assert c.get("/v1/traces", params={"limit": 0}).status_code == 422

        one = c.get(f"/v1/traces/{ep0[0]['id']}").json()
        for field in ("world", "description", "parsed_subgoal", "plan", "validation", "backend", "cached", "latency_ms", "prompt_version"):
            assert field in one
        assert one["validation"] == "ok" and one["world"]["mission"]
        missing = c.get("/v1/traces/does-not-exist")
        assert missing.status_code == 404 and missing.json()["error"] == "trace not found"

        runs = {r["run_id"]: r for r in c.get("/v1/runs").json()}
        assert runs["run-x"]["decisions"] == 6 and runs["run-x"]["cached"] == 1 and runs["run-x"]["episodes"] == 2
        assert runs["run-y"]["decisions"] == 1
        assert runs["run-x"]["first_seen"] <= runs["run-x"]["last_seen"]


def test_cache_stats_health_ready_metrics_docs(start_planner, worlds, body) -> None:
    server = start_planner()
    with server.client() as c:
        c.post("/v1/plan", json=body(worlds[0]))
        c.post("/v1/plan", json=body(worlds[0]))
        stats = c.get("/v1/cache/stats").json()
        assert (stats["hits"], stats["misses"], stats["count"]) == (1, 1, 1)
        assert stats["size_bytes"] > 0
        assert c.get("/healthz").json() == {"status": "ok"}
        assert c.get("/readyz").json()["status"] == "ready"
        text = c.get("/metrics").text
        assert re.search(r'lgrl_planner_http_requests_total\{method="POST",route="/v1/plan",status="200"\} 2\.0', text)
        assert "lgrl_planner_cache_hits_total 1.0" in text
        assert "lgrl_planner_cache_misses_total 1.0" in text
        assert 'lgrl_planner_backend_calls_total{backend="rule"} 1.0' in text
        assert "lgrl_planner_http_request_seconds_bucket" in text
        assert c.get("/nowhere").json()["error"] == "Not Found"
        spec = c.get("/openapi.json").json()
        plan_body = spec["paths"]["/v1/plan"]["post"]["requestBody"]["content"]["application/json"]["schema"]
        assert plan_body["examples"][0]["world"]["mission"]
        assert "/v1/traces/{trace_id}" in spec["paths"]


def test_restart_keeps_cache_and_traces(start_planner, worlds, body) -> None:
    server = start_planner()
    with server.client() as c:
        first = c.post("/v1/plan", json=body(worlds[5], run_id="run-r")).json()
    server.restart()
    with server.client() as c:
        again = c.post("/v1/plan", json=body(worlds[5], run_id="run-r")).json()
        assert again["cached"] is True and again["subgoal"] == first["subgoal"]
        assert c.get(f"/v1/traces/{first['trace_id']}").status_code == 200
        assert c.get(f"/v1/traces/{again['trace_id']}").json()["source_trace_id"] == first["trace_id"]


def test_no_plan_is_logged_as_information(start_planner, worlds, body) -> None:
    # The rule planner's "no plan" is an answer about the world (the agent destroyed the box); a
    # training run gets thousands, so they must not fill the log at WARNING.
    server = start_planner()
    world = next(w for w in worlds if w["mission"] == "pick up the purple box")
    no_box = {**world, "objects": [o for o in world["objects"] if o["type"] != "box"]}
    with server.client() as c:
        r = c.post("/v1/plan", json=body(no_box, episode_id="destroyed"))
        metrics = c.get("/metrics").text
    assert r.status_code == 502 and PlanError.model_validate(r.json()).error == "no plan", r.text
    # Counted apart from failures, so a load test can tell the two 502s apart.
    assert "lgrl_planner_no_plan_answers_total 1.0" in metrics and 'lgrl_planner_errors_total{status="502"} 1.0' in metrics
    server.stop()
    said = [ln for ln in server.log().splitlines() if "no purple box" in ln]
    assert len(said) == 2, said  # the chain's fallback and the failed decision
    assert all(" INFO " in ln for ln in said), said
