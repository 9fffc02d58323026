"""Only the primary backend's answers are cached: a fallback answer given during an outage of
the LLM must not be served from the cache once the LLM is back.

A real planner (subprocess) with `--backend openai-compatible` points at the fake OpenAI server
(tests/planner/fake_openai.py), which first answers every call with HTTP 500: the rule backend
answers, uncached, and an identical request asks the LLM again. Then the fake server answers
well: that answer is the LLM's, it is cached, and the next identical request is a hit that calls
no one.
"""

from __future__ import annotations

from typing import Any

try:
    from .conftest_fake import _openai_server_session, openai_server
    from .fake_openai import FakeOpenAI, answer, http_error
except ImportError:  # tests/planner is not a package
    from conftest_fake import _openai_server_session, openai_server
    from fake_openai import FakeOpenAI, answer, http_error

__all__ = ["_openai_server_session", "openai_server"]  # fixtures, imported for pytest

RETRIES = 1  # so each decision during the outage makes exactly 1 + RETRIES calls


def _planner_env(server: FakeOpenAI) -> dict[str, str]:
    return {
        "LGRL_PLANNER_COMPAT_BASE_URL": server.base_url,
        "LGRL_PLANNER_MAX_RETRIES": str(RETRIES),
        "LGRL_PLANNER_BACKOFF_BASE_S": "0.01",
        "LGRL_PLANNER_BACKOFF_MAX_S": "0.02",
    }


def test_a_fallback_answer_is_not_cached_and_the_primary_answer_is(
    start_planner, openai_server: FakeOpenAI, worlds, body, answer_for
) -> None:
    world = worlds[5]
    request: dict[str, Any] = body(world, run_id="run-fallback")
    openai_server.default = http_error(500)  # an outage: every call fails
    planner = start_planner(args=["--backend", "openai-compatible"], env=_planner_env(openai_server))

    with planner.client() as c:
        during = [c.post("/v1/plan", json=request) for _ in range(2)]
        calls_during = len(openai_server.requests)
        openai_server.default = answer(answer_for(world))  # the LLM is back
        back = c.post("/v1/plan", json=request)
        calls_back = len(openai_server.requests)
        again = c.post("/v1/plan", json=request)
        calls_again = len(openai_server.requests)
        stats = c.get("/v1/cache/stats").json()
        traces = c.get("/v1/traces", params={"run_id": "run-fallback", "limit": 10}).json()["traces"][::-1]

    assert [r.status_code for r in [*during, back, again]] == [200] * 4
    first, second = during[0].json(), during[1].json()
    # During the outage: the rule backend answers, twice, and neither answer is a hit.
    assert (first["backend"], first["cached"]) == ("rule", False)
    assert (second["backend"], second["cached"]) == ("rule", False)
    # The second identical request asked the LLM again (with its retry), instead of a cache hit.
    assert calls_during == 2 * (1 + RETRIES)
    # The LLM is back: its answer is used and cached; the next identical request is a hit.
    assert (back.json()["backend"], back.json()["cached"]) == ("openai-compatible", False)
    assert calls_back == calls_during + 1
    assert (again.json()["backend"], again.json()["cached"]) == ("openai-compatible", True)
    assert calls_again == calls_back
    assert again.json()["subgoal"] == back.json()["subgoal"] == first["subgoal"]
    assert stats["count"] == 1  # only the LLM's answer is stored

    # The traces say what happened, in order: two fallbacks, the LLM, then a hit on its answer.
    assert [(t["backend"], t["cached"]) for t in traces] == [
        ("rule", False), ("rule", False), ("openai-compatible", False), ("openai-compatible", True),
    ]  # fmt: skip
    assert traces[0]["fallbacks"] == traces[1]["fallbacks"] == ["openai-compatible"]
    assert traces[0]["retries"] == traces[1]["retries"] == RETRIES
    assert traces[2]["fallbacks"] == [] and traces[3]["source_trace_id"] == traces[2]["id"]
