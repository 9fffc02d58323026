"""Backend faults end to end (issue 8): a real planner (subprocess) whose LLM backend is the
fake OpenAI-compatible server on 127.0.0.1, scripted to stall, to drop the connection in the
middle of its answer, to answer HTTP 200 with garbage, or to answer 429 for ever. Each time the
decision still comes, from the rule fallback, within the total deadline, and its trace says what
happened (the failed backend, its errors and attempts)."""

from __future__ import annotations

import time
from typing import Any

import pytest

try:
    from .conftest_fake import _openai_server_session, openai_server
    from .fake_openai import FakeOpenAI, Reply, dropped, http_error, slow
except ImportError:  # tests/planner is not a package
    from conftest_fake import _openai_server_session, openai_server
    from fake_openai import FakeOpenAI, Reply, dropped, http_error, slow

__all__ = ["_openai_server_session", "openai_server"]  # fixtures, imported for pytest

DEADLINE_S = 3.0
ATTEMPT_TIMEOUT_S = 0.8
SLACK_S = 1.5  # process and loopback overhead on two busy cores, on top of the deadline

FAULTS: dict[str, tuple[Reply, str]] = {
    # fault: (what the server does on every call, a word the trace's errors must contain)
    "stall": (slow(30.0), "no answer within"),
    "drop-mid-answer": (dropped(), "peer closed"),
    "garbage-200": (Reply(raw_body="<html>upstream gateway says hi</html>"), "not"),
    "endless-429": (http_error(429, retry_after="1"), "429"),
}


def _planner_env(server: FakeOpenAI) -> dict[str, str]:
    return {
        "LGRL_PLANNER_COMPAT_BASE_URL": server.base_url,
        "LGRL_PLANNER_TOTAL_DEADLINE_S": str(DEADLINE_S),
        "LGRL_PLANNER_ATTEMPT_TIMEOUT_S": str(ATTEMPT_TIMEOUT_S),
        "LGRL_PLANNER_MAX_RETRIES": "10",  # the deadline, not the retry count, must end it
        "LGRL_PLANNER_BACKOFF_BASE_S": "0.05",
        "LGRL_PLANNER_BACKOFF_MAX_S": "0.2",
    }


@pytest.fixture(scope="module")
def faulty_planner(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory):
    """One planner for the module; each test scripts the fake server's behaviour."""
    server: FakeOpenAI = request.getfixturevalue("_openai_server_session")
    from conftest import PlannerServer  # tests/planner/conftest.py

    planner = PlannerServer(tmp_path_factory.mktemp("faults") / "data", args=["--backend", "openai-compatible"],
                            env=_planner_env(server)).start()  # fmt: skip
    yield planner
    planner.stop()


@pytest.mark.parametrize("fault", list(FAULTS))
def test_the_decision_comes_within_the_deadline_and_the_trace_says_why(
    fault: str, faulty_planner, openai_server: FakeOpenAI, worlds, body
) -> None:
    behaviour, word = FAULTS[fault]
    openai_server.default = behaviour
    run_id = f"fault-{fault}"
    request: dict[str, Any] = body(worlds[7], run_id=run_id)
    with faulty_planner.client() as client:  # 30 s timeout, well past the deadline
        t0 = time.monotonic()
        r = client.post("/v1/plan", json=request)
        elapsed = time.monotonic() - t0
        trace = client.get(f"/v1/traces/{r.json()['trace_id']}").raise_for_status().json()

    assert r.status_code == 200, r.text
    answer = r.json()
    assert (answer["backend"], answer["cached"]) == ("rule", False)
    assert elapsed <= DEADLINE_S + SLACK_S, f"{fault}: answered after {elapsed:.1f}s, deadline {DEADLINE_S}s"
    assert openai_server.requests, "the LLM was never asked"
    assert trace["fallbacks"] == ["openai-compatible"] and trace["backend"] == "rule" and trace["valid"]
    errors = " ".join(trace["errors"]).lower()
    assert word in errors, f"{fault}: the trace's errors do not say what happened: {trace['errors']}"
    assert trace["attempts"], "the trace lists no attempts"
    if fault in ("stall", "drop-mid-answer", "endless-429"):  # retryable: retried until the deadline
        assert trace["retries"] >= 1, trace


def test_the_llm_answers_again_once_the_fault_is_gone(faulty_planner, openai_server: FakeOpenAI, worlds, body, answer_for) -> None:
    openai_server.default = Reply(content=answer_for(worlds[8]))
    with faulty_planner.client() as client:
        r = client.post("/v1/plan", json=body(worlds[8], run_id="fault-over")).raise_for_status().json()
    assert r["backend"] == "openai-compatible"
