"""Bearer tokens, body limits, field errors, and keys that never leak."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import httpx
import pytest

from lgrl_planner.security import RedactingFilter

try:
    from .conftest_fake import _openai_server_session, openai_server
    from .fake_openai import FakeOpenAI, Reply, http_error
except ImportError:  # tests/planner is not a package
    from conftest_fake import _openai_server_session, openai_server
    from fake_openai import FakeOpenAI, Reply, http_error

__all__ = ["_openai_server_session", "openai_server"]  # fixtures, imported for pytest

TOKEN = "tok-0123456789abcdef"


HEALTH = {"/healthz", "/readyz"}


def assert_never_leaked(secret: str, answers: list[str], server) -> None:
    """`secret` is in no answer body, not in the (stopped) planner's log, and in no file of its data dir."""
    for text in answers:
        assert secret not in text
    assert secret not in server.log()
    for path in server.data_dir.rglob("*"):
        if path.is_file():
            assert secret.encode() not in path.read_bytes(), path


def test_tokens_guard_every_route_but_health(start_planner, worlds, body) -> None:
    server = start_planner(env={"LGRL_PLANNER_AUTH_TOKENS": f"other-token,{TOKEN}"})
    with server.client() as c:
        schema = c.get("/openapi.json", headers={"Authorization": f"Bearer {TOKEN}"}).raise_for_status().json()
        routes = [(m.upper(), p.replace("{trace_id}", "x")) for p, ops in schema["paths"].items() for m in ops]
        routes += [("GET", "/openapi.json"), ("GET", "/docs")]
        assert len(routes) >= 10
        for method, path in routes:
            r = c.request(method, path, json={} if method == "POST" else None)
            if path in HEALTH:
                assert r.status_code == 200, path
                continue
            assert r.status_code == 401, (method, path, r.status_code)
            assert "Bearer" in r.json()["detail"]
        assert c.post("/v1/plan", json=body(worlds[0])).status_code == 401
        assert c.post("/v1/plan", json=body(worlds[0]), headers={"Authorization": "Bearer wrong"}).status_code == 401
        assert c.post("/v1/plan", json=body(worlds[0]), headers={"Authorization": f"Basic {TOKEN}"}).status_code == 401
        assert c.get("/healthz").status_code == 200
        assert c.get("/readyz").status_code == 200
        ok = c.post("/v1/plan", json=body(worlds[0]), headers={"Authorization": f"Bearer {TOKEN}"})
        assert ok.status_code == 200
        assert c.get("/v1/runs", headers={"Authorization": "Bearer other-token"}).status_code == 200
    assert TOKEN not in server.log()


def test_body_over_the_limit_is_413(start_planner, worlds, body) -> None:
    server = start_planner(env={"LGRL_PLANNER_MAX_BODY_BYTES": "4096"})
    big = {"requests": [body(worlds[i % len(worlds)]) for i in range(20)]}
    with server.client() as c:
        r = c.post("/v1/plan/batch", json=big)
        assert r.status_code == 413 and "4096" in r.json()["detail"]

        def chunks():  # no Content-Length: the limit still holds for a streamed body
            yield b'{"requests": ['
            for _ in range(100):
                yield b'{"run_id": "r", "episode_id": "e", "world": {}},'
            yield b"]}"

        r = c.post("/v1/plan/batch", content=chunks(), headers={"Content-Type": "application/json"})
        assert r.status_code == 413
        assert c.post("/v1/plan", json=body(worlds[0])).status_code == 200


@pytest.mark.parametrize(
    ("change", "loc"),
    [
        (lambda w: {**w, "agent": {**w["agent"], "pos": [99, 1]}}, ["world"]),
        (lambda w: {**w, "width": "wide"}, ["world", "width"]),
        (lambda w: {**w, "objects": [{"type": "dragon", "pos": [1, 1]}]}, ["world", "objects", 0, "type"]),
        (lambda w: {**w, "mission": "x" * 5000}, ["world", "mission"]),
        (lambda w: {k: v for k, v in w.items() if k != "agent"}, ["world", "agent"]),
        (lambda w: {**w, "colour": "red"}, ["world", "colour"]),
    ],
)
def test_malformed_world_is_422_naming_the_field(planner, worlds, body, change, loc) -> None:
    with planner.client() as c:
        r = c.post("/v1/plan", json=body(change(worlds[0])))
    assert r.status_code == 422
    payload = r.json()
    assert payload["error"] == "invalid plan request"
    assert any(e["loc"][: len(loc)] == loc for e in payload["detail"]), payload


@pytest.mark.parametrize("where", ["request", "batch item", "history item"])
def test_unknown_fields_are_rejected_by_name(planner, worlds, body, where: str) -> None:
    with planner.client() as c:
        if where == "request":
            r = c.post("/v1/plan", json={**body(worlds[0]), "temperature": 2})
        elif where == "batch item":
            r = c.post("/v1/plan/batch", json={"requests": [{**body(worlds[0]), "temperature": 2}]})
        else:
            step = {"verb": "go_to", "object": {"type": "door", "color": "red"}, "text": "go to the red door", "why": 1}
            r = c.post("/v1/plan", json=body(worlds[0], history=[step]))
    if where == "batch item":  # the batch answers; the item carries its own 422
        assert r.status_code == 200
        item = r.json()["responses"][0]
        assert item["status"] == 422 and "temperature" in str(item["detail"])
        return
    assert r.status_code == 422
    name = "temperature" if where == "request" else "why"
    assert any(name in e["loc"] and e["type"] == "extra_forbidden" for e in r.json()["detail"]), r.json()


def test_not_json_is_422_not_500(planner) -> None:
    with planner.client() as c:
        for path in ("/v1/plan", "/v1/plan/batch"):
            r = c.post(path, content=b"{nope", headers={"Content-Type": "application/json"})
            assert r.status_code == 422, path


def test_a_canary_key_never_leaks(start_planner, scripted_llm, answer_for, worlds, body, tmp_path: Path) -> None:
    canary = "sk-canary-7f3a9b21c4d5e6f7"
    llm = scripted_llm(answer_for(worlds[0]), delay_s=0.0)
    server = start_planner(
        args=["--backend", "openai-compatible", "--log-level", "DEBUG"],
        env={
            "LGRL_PLANNER_API_KEY": canary,
            "DEEPSEEK_API_KEY": canary,
            "OPENAI_API_KEY": canary,
            "LGRL_PLANNER_COMPAT_BASE_URL": llm.url,
        },
    )
    bodies = []
    with server.client() as c:
        bodies.append(c.post("/v1/plan", json=body(worlds[0])).text)
        bodies.append(c.post("/v1/plan", json=body(worlds[1])).text)  # the scripted answer does not fit: fallback
        bodies.append(c.post("/v1/plan", json=body(worlds[0], backend="deepseek")).text)  # unreachable API: falls back
        bodies.append(c.post("/v1/plan", json=body({**worlds[0], "step": -1})).text)
        bodies.append(c.post("/v1/plan/batch", json={"requests": [body(worlds[2]), {"bad": canary}]}).text)
        for path in ("/v1/traces?limit=500", "/v1/runs", "/v1/cache/stats", "/metrics", "/readyz", "/openapi.json"):
            bodies.append(c.get(path).text)
    server.stop()
    assert_never_leaked(canary, bodies, server)


def test_a_canary_key_echoed_by_the_backend_never_leaks(start_planner, openai_server: FakeOpenAI, worlds, body) -> None:
    """Real APIs quote the key they were sent in their error messages ("Incorrect API key
    provided: sk-..."): on every error path the planner's traces, logs, metrics, cache files and
    answers must hold it redacted."""
    canary = "sk-canary-echo-5e4d3c2b1a09"
    openai_server.script(
        http_error(401, error=f"Incorrect API key provided: {canary}"),
        http_error(500, error=f"upstream rejected key {canary}"),
        http_error(500, error=f"upstream rejected key {canary}"),
        Reply(raw_body=f'{{"error": "echo {canary}", "choices": "{canary}"}}'),
        Reply(content=f"Reasoning about {canary}.\nSubgoal: fly to the moon"),
        Reply(content=f"Still {canary}.\nSubgoal: fly to the moon"),
    )
    server = start_planner(
        args=["--backend", "openai-compatible", "--log-level", "DEBUG"],
        env={"LGRL_PLANNER_API_KEY": canary, "LGRL_PLANNER_COMPAT_BASE_URL": openai_server.base_url,
             "LGRL_PLANNER_MAX_RETRIES": "1", "LGRL_PLANNER_BACKOFF_BASE_S": "0.01", "LGRL_PLANNER_BACKOFF_MAX_S": "0.02"},
    )  # fmt: skip
    texts = []
    with server.client() as c:
        for i in range(4):  # 401; 500 twice; a garbage 200; an answer that does not fit, twice
            r = c.post("/v1/plan", json=body(worlds[i], run_id="canary-echo"))
            assert r.status_code == 200 and r.json()["backend"] == "rule", r.text
            texts.append(r.text)
        for path in ("/v1/traces?limit=500&run_id=canary-echo", "/metrics", "/readyz", "/v1/cache/stats"):
            texts.append(c.get(path).text)
    assert len(openai_server.requests) == 6, "the scripted faults were not all exercised"
    assert openai_server.requests[0]["authorization"] == f"Bearer {canary}"  # the key was really sent
    server.stop()
    kept = [t["errors"] + [a.get("error") for a in t["attempts"]] for t in json.loads(texts[4])["traces"]]
    assert "Incorrect API key provided: ***" in str(kept), kept  # the traces kept the errors, the key masked
    assert_never_leaked(canary, texts, server)


def test_redacting_filter_masks_secrets_and_bearer_tokens() -> None:
    f = RedactingFilter(["s3cret-value"])
    rec = logging.LogRecord("x", logging.INFO, __file__, 1, "key %s header %s", ("s3cret-value", "Bearer abc.def"), None)
    f.filter(rec)
    assert rec.getMessage() == "key [redacted] header Bearer [redacted]"


def test_unauthorized_client_error_body_has_no_token(start_planner, worlds) -> None:
    server = start_planner(env={"LGRL_PLANNER_AUTH_TOKENS": TOKEN})
    r = httpx.get(server.url + "/v1/runs", headers={"Authorization": "Bearer tok-guess"})
    assert r.status_code == 401 and "tok-guess" not in r.text and TOKEN not in r.text
