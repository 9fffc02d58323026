"""The OpenAI-compatible client against a real local server (tests/planner/fake_openai.py), the
presets, the rule backend and the simulated noisy-rule backend.

Every fault the server can script ends in the documented retry, re-ask or failure, and shows in
the BackendAnswer (retries, errors, tokens, raw completion) or in the CallFailed's log.
"""

from __future__ import annotations

import asyncio
import email.utils
import logging
import random
import time
from collections.abc import Coroutine
from datetime import datetime, timedelta, timezone
from typing import Any, TypeVar

import pytest
from pydantic import SecretStr

from lgrl_shared.grammar import make_subgoal

from lgrl_planner.backends.base import BackendAnswer
from lgrl_planner.backends.dialogue import CallFailed
from lgrl_planner.backends.noisy import ERROR_KINDS, NoisyConfig, NoisyRuleBackend
from lgrl_planner.backends.openai_compat import ChatConfig, OpenAICompatBackend, backoff_delay, parse_retry_after
from lgrl_planner.backends.presets import chat_config as preset_config
from lgrl_planner.backends.rule import rule_plan
from lgrl_planner.backends.rule_backend import RuleBackend
from lgrl_planner.cache import cache_key
from lgrl_planner.prompts import PROMPT_VERSION
from lgrl_planner.settings import Settings

try:
    from .conftest_fake import DESCRIPTION, TEST_KEY, _openai_server_session, chat_config, openai_server, unlock_world
    from .fake_openai import FakeOpenAI, Reply, answer, http_error, json_answer, reasoner, slow, truncated
except ImportError:  # tests/planner is not a package
    from conftest_fake import DESCRIPTION, TEST_KEY, _openai_server_session, chat_config, openai_server, unlock_world
    from fake_openai import FakeOpenAI, Reply, answer, http_error, json_answer, reasoner, slow, truncated

__all__ = ["_openai_server_session", "openai_server"]  # fixtures, imported for pytest

T = TypeVar("T")
KEY_GOOD = "Subgoal: pick up the purple key"


def run(coro: Coroutine[Any, Any, T]) -> T:
    return asyncio.run(coro)


class Sleeps:
    """Records backoff delays instead of waiting them (Retry-After of seconds stays instant)."""

    def __init__(self) -> None:
        self.delays: list[float] = []

    async def __call__(self, delay: float) -> None:
        self.delays.append(delay)


async def ask(config: ChatConfig, sleep: Sleeps | None = None, world=None, history=()) -> BackendAnswer:
    backend = OpenAICompatBackend(config, rng=random.Random(0), **({"sleep": sleep} if sleep else {}))
    try:
        return await backend.plan(world or unlock_world(), list(history), DESCRIPTION)
    finally:
        await backend.aclose()


def fail(config: ChatConfig, sleep: Sleeps | None = None) -> CallFailed:
    with pytest.raises(CallFailed) as err:
        run(ask(config, sleep))
    return err.value


# --- answers ----------------------------------------------------------------------------------


def test_good_answer_sends_key_and_decoding_parameters(openai_server: FakeOpenAI) -> None:
    openai_server.expected_key = TEST_KEY
    openai_server.script(answer(KEY_GOOD))
    got = run(ask(chat_config(openai_server, temperature=0.3, top_p=0.9, max_tokens=256)))
    assert got.subgoal.text == "pick up the purple key" and got.plan == [got.subgoal]
    assert (got.backend, got.model) == ("openai-compatible", "fake-model")
    assert (got.retries, got.errors) == (0, [])
    assert (got.prompt_tokens, got.completion_tokens) == (50, 20)
    assert got.raw_completion == KEY_GOOD
    assert got.prompt is not None and "<task>\"pick up the purple box\"</task>" in got.prompt
    [request] = openai_server.requests
    assert request["authorization"] == f"Bearer {TEST_KEY}"
    body = request["body"]
    assert (body["model"], body["temperature"], body["top_p"], body["max_tokens"]) == ("fake-model", 0.3, 0.9, 256)
    assert [m["role"] for m in body["messages"]] == ["system", "user"]


def test_chain_of_thought_keeps_its_reasoning(openai_server: FakeOpenAI) -> None:
    openai_server.script(answer("The door is locked.\nThe key is in this room.\nSubgoal: grab the purple key"))
    got = run(ask(chat_config(openai_server)))
    assert got.subgoal.text == "pick up the purple key"
    assert got.reasoning == "The door is locked.\nThe key is in this room."


def test_json_answer_gives_a_plan(openai_server: FakeOpenAI) -> None:
    openai_server.script(
        json_answer("pick up the purple key", ["pick up the purple key", "open the purple door", "eat the door",
                                                "drop the purple key", "pick up the purple box"])
    )
    got = run(ask(chat_config(openai_server)))
    assert [s.text for s in got.plan] == [
        "pick up the purple key", "open the purple door", "drop the purple key", "pick up the purple box",
    ]
    assert got.reasoning == "the key opens the door"


@pytest.mark.parametrize(
    ("bad", "reason"),
    [
        (answer("I would rather not say."), "no action I can carry out"),
        (answer(""), "the answer is empty"),
        (truncated(), "cut off at the token limit"),
        (answer("Subgoal: pick up the red key"), "no red key in the known world"),
    ],
    ids=["garbage", "blank", "length", "wrong-colour"],
)
def test_unusable_answer_is_reasked_once_with_the_reason(openai_server: FakeOpenAI, bad: Reply, reason: str) -> None:
    openai_server.script(bad, answer(KEY_GOOD))
    got = run(ask(chat_config(openai_server)))
    assert got.subgoal.text == "pick up the purple key"
    assert got.retries == 0
    assert len(got.errors) == 1 and got.errors[0].startswith("answer 1 unusable: ") and reason in got.errors[0]
    assert (got.prompt_tokens, got.completion_tokens) == (100, 40)
    first, second = openai_server.bodies
    sent = second["messages"]
    assert [m["role"] for m in sent] == ["system", "user", "assistant", "user"]
    assert sent[:2] == first["messages"] and sent[2]["content"] == (bad.content or "")
    assert reason in sent[3]["content"]
    assert got.prompt is not None and reason in got.prompt  # the trace shows the whole conversation
    assert got.raw_completion == f"[answer 1]\n{bad.content}\n\n[answer 2]\n{KEY_GOOD}"


def test_still_unusable_after_the_reask_fails_with_the_log(openai_server: FakeOpenAI) -> None:
    openai_server.script(answer("no idea"), answer("Subgoal: fly to the moon"))
    err = fail(chat_config(openai_server))
    assert len(openai_server.requests) == 2
    assert err.backend == "openai-compatible" and not err.retryable and err.status is None
    assert "no usable answer after one re-ask" in str(err)
    assert err.log.completions == ["no idea", "Subgoal: fly to the moon"]
    assert [e.split(":")[0] for e in err.log.errors] == ["answer 1 unusable", "answer 2 unusable"]


def test_reasoner_reasoning_is_recorded_and_never_sent_back(openai_server: FakeOpenAI) -> None:
    openai_server.script(
        reasoner("THOUGHT-1: the key is purple.", "hmm"),
        reasoner("THOUGHT-2: the key first.", KEY_GOOD),
    )
    got = run(ask(chat_config(openai_server, model="deepseek-reasoner")))
    assert got.subgoal.text == "pick up the purple key"
    assert got.reasoning == "[answer 1]\nTHOUGHT-1: the key is purple.\n\n[answer 2]\nTHOUGHT-2: the key first."
    second = openai_server.bodies[1]["messages"]
    assert all(set(m) == {"role", "content"} for m in second)  # the server 400s on reasoning_content
    assert not any("THOUGHT" in m["content"] for m in second)
    assert second[2] == {"role": "assistant", "content": "hmm"}


def test_one_keep_alive_client_serves_many_decisions(openai_server: FakeOpenAI) -> None:
    openai_server.default = answer(KEY_GOOD)

    async def scenario() -> list[BackendAnswer]:
        backend = OpenAICompatBackend(chat_config(openai_server))
        try:
            sequential = [await backend.plan(unlock_world(), [], DESCRIPTION) for _ in range(3)]
            concurrent = await asyncio.gather(*(backend.plan(unlock_world(), [], DESCRIPTION) for _ in range(20)))
            return [*sequential, *concurrent]
        finally:
            await backend.aclose()

    answers = run(scenario())
    assert len(answers) == 23 and all(a.subgoal.text == "pick up the purple key" for a in answers)
    ports = [r["client_port"] for r in openai_server.requests]
    assert len(ports) == 23 and len(set(ports[:3])) == 1  # the sequential calls reuse one connection


# --- retries ----------------------------------------------------------------------------------


def test_429_honours_retry_after_seconds(openai_server: FakeOpenAI) -> None:
    openai_server.script(http_error(429, retry_after="3"), answer(KEY_GOOD))
    sleeps = Sleeps()
    got = run(ask(chat_config(openai_server), sleeps))
    assert got.subgoal.text == "pick up the purple key"
    assert got.retries == 1 and sleeps.delays == [3.0]
    assert got.errors == ["attempt 1: HTTP 429: scripted error"]


def test_429_honours_retry_after_http_date(openai_server: FakeOpenAI) -> None:
    when = email.utils.format_datetime(datetime.now(timezone.utc) + timedelta(seconds=4), usegmt=True)
    openai_server.script(http_error(429, retry_after=when), answer(KEY_GOOD))
    sleeps = Sleeps()
    run(ask(chat_config(openai_server), sleeps))
    [delay] = sleeps.delays
    assert 2.5 <= delay <= 4.0  # the date has whole seconds


def test_5xx_are_retried_with_growing_jittered_backoff(openai_server: FakeOpenAI) -> None:
    openai_server.script(http_error(500), http_error(503), answer(KEY_GOOD))
    sleeps = Sleeps()
    got = run(ask(chat_config(openai_server, backoff_base_s=0.1, backoff_max_s=10.0), sleeps))
    assert got.retries == 2
    assert [e.split(":")[1].strip() for e in got.errors] == ["HTTP 500", "HTTP 503"]
    assert 0.05 <= sleeps.delays[0] <= 0.1 and 0.1 <= sleeps.delays[1] <= 0.2


def test_retries_are_bounded(openai_server: FakeOpenAI) -> None:
    openai_server.script(http_error(502), http_error(500), http_error(503), answer(KEY_GOOD))
    err = fail(chat_config(openai_server, max_retries=2), Sleeps())
    assert len(openai_server.requests) == 3
    assert err.status == 503 and err.retryable and "gave up after 3 attempts" in str(err)
    assert err.log.retries == 2


@pytest.mark.parametrize("status", [400, 401, 402, 403, 404, 422])
def test_client_errors_are_never_retried(openai_server: FakeOpenAI, status: int) -> None:
    openai_server.script(http_error(status), answer(KEY_GOOD))
    err = fail(chat_config(openai_server), Sleeps())
    assert len(openai_server.requests) == 1
    assert err.status == status and not err.retryable and str(err) == f"openai-compatible: scripted error (HTTP {status})"


def test_slow_answer_times_out_and_is_retried(openai_server: FakeOpenAI) -> None:
    openai_server.script(slow(1.0), answer(KEY_GOOD))
    got = run(ask(chat_config(openai_server, attempt_timeout_s=0.3)))
    assert got.subgoal.text == "pick up the purple key"
    assert got.retries == 1 and got.errors == ["attempt 1: no answer within 0.3s"]


def test_deadline_bounds_the_whole_decision(openai_server: FakeOpenAI) -> None:
    openai_server.script(*[slow(1.0) for _ in range(6)])
    t0 = time.monotonic()
    err = fail(chat_config(openai_server, attempt_timeout_s=0.2, deadline_s=0.5, max_retries=10))
    assert time.monotonic() - t0 < 1.5  # 0.5 s and some slack for a busy machine
    assert err.retryable and ("deadline" in str(err))


def test_retry_after_past_the_deadline_gives_up_at_once(openai_server: FakeOpenAI) -> None:
    openai_server.script(http_error(429, retry_after="30"), answer(KEY_GOOD))
    sleeps = Sleeps()
    err = fail(chat_config(openai_server, deadline_s=5.0), sleeps)
    assert sleeps.delays == [] and len(openai_server.requests) == 1
    assert err.status == 429 and "would pass the decision's deadline" in str(err)


def test_connection_refused_is_retried_then_fails() -> None:
    # A port that was free a moment ago: nothing listens there.
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    config = ChatConfig(backend="openai-compatible", base_url=f"http://127.0.0.1:{port}/v1", model="m", max_retries=1,
                        backoff_base_s=0.0)
    err = fail(config, Sleeps())
    assert err.retryable and err.log.retries == 1 and "connection error" in err.log.errors[0]


def test_broken_200_is_not_a_completion(openai_server: FakeOpenAI) -> None:
    openai_server.script(Reply(raw_body='{"object": "chat.completion", "choices": []}'))
    err = fail(chat_config(openai_server))
    assert "not a chat completion" in str(err) and not err.retryable


# --- secrets ----------------------------------------------------------------------------------


def test_key_never_appears_in_errors_logs_or_reprs(openai_server: FakeOpenAI, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG)
    openai_server.script(
        http_error(500, error=f"upstream rejected key {TEST_KEY}"),
        http_error(401, error=f"Incorrect API key provided: {TEST_KEY}"),
    )
    config = chat_config(openai_server)
    err = fail(config, Sleeps())
    assert err.status == 401
    texts = [str(err), *err.log.errors, repr(config), caplog.text]
    assert all(TEST_KEY not in t for t in texts)
    assert "Incorrect API key provided: ***" in str(err)


def test_wrong_key_is_a_401_without_retry(openai_server: FakeOpenAI) -> None:
    openai_server.expected_key = "the-right-key"
    openai_server.script(answer(KEY_GOOD))
    err = fail(chat_config(openai_server), Sleeps())
    assert err.status == 401 and len(openai_server.requests) == 1


# --- helpers ----------------------------------------------------------------------------------


def test_parse_retry_after() -> None:
    now = datetime(2025, 1, 1, 12, 0, 0, tzinfo=timezone.utc)
    assert parse_retry_after("7", now) == 7.0
    assert parse_retry_after(" 1.5 ", now) == 1.5
    assert parse_retry_after("-3", now) == 0.0
    assert parse_retry_after("Wed, 01 Jan 2025 12:00:10 GMT", now) == 10.0
    assert parse_retry_after("Wed, 01 Jan 2025 11:00:00 GMT", now) == 0.0
    assert parse_retry_after("soon", now) is None
    assert parse_retry_after(None, now) is None


def test_backoff_delay_bounds() -> None:
    config = ChatConfig(backend="x", base_url="http://h", model="m", backoff_base_s=0.5, backoff_max_s=4.0)
    rng = random.Random(1)
    for attempt, (lo, hi) in enumerate([(0.25, 0.5), (0.5, 1.0), (1.0, 2.0), (2.0, 4.0), (2.0, 4.0)]):
        for _ in range(50):
            assert lo <= backoff_delay(attempt, None, config, rng) <= hi
    assert backoff_delay(0, 9.0, config, rng) == 9.0  # Retry-After is a floor, above the cap too


# --- presets ----------------------------------------------------------------------------------


def test_presets(monkeypatch: pytest.MonkeyPatch) -> None:
    for var in ("DEEPSEEK_API_KEY", "OPENAI_API_KEY", "LGRL_PLANNER_API_KEY"):
        monkeypatch.delenv(var, raising=False)
    with pytest.raises(ValueError, match="DEEPSEEK_API_KEY"):
        preset_config("deepseek", Settings())
    with pytest.raises(ValueError, match="OPENAI_API_KEY"):
        preset_config("openai", Settings())
    with pytest.raises(ValueError, match="unknown LLM preset"):
        preset_config("claude", Settings())
    monkeypatch.setenv("DEEPSEEK_API_KEY", TEST_KEY)
    monkeypatch.setenv("OPENAI_API_KEY", TEST_KEY)
    monkeypatch.setenv("LGRL_PLANNER_DEEPSEEK_MODEL", "deepseek-reasoner")
    settings = Settings(temperature=0.5, max_tokens=300, attempt_timeout_s=7.0)
    ds = preset_config("deepseek", settings)
    assert (ds.backend, ds.model, ds.url) == ("deepseek", "deepseek-reasoner", "https://api.deepseek.com/v1/chat/completions")
    assert ds.api_key is not None and ds.api_key.get_secret_value() == TEST_KEY
    assert (ds.temperature, ds.max_tokens, ds.attempt_timeout_s) == (0.5, 300, 7.0)
    oa = preset_config("openai", settings)
    assert (oa.model, oa.url) == ("gpt-4o", "https://api.openai.com/v1/chat/completions")
    compat = preset_config("openai-compatible", Settings(compat_base_url="http://127.0.0.1:11434/v1/", compat_model="llama3"))
    assert (compat.url, compat.model, compat.api_key) == ("http://127.0.0.1:11434/v1/chat/completions", "llama3", None)


def test_compatible_server_without_key_sends_no_authorization(openai_server: FakeOpenAI) -> None:
    openai_server.script(answer(KEY_GOOD))
    run(ask(chat_config(openai_server, api_key=None)))
    assert openai_server.requests[0]["authorization"] is None


def test_cache_identity_has_model_decoding_and_version_but_no_key(openai_server: FakeOpenAI) -> None:
    backend = OpenAICompatBackend(chat_config(openai_server, temperature=0.7))
    identity = backend.cache_identity()
    run(backend.aclose())
    assert identity["model"] == "fake-model" and identity["temperature"] == 0.7
    assert identity["prompt_version"] == PROMPT_VERSION
    assert TEST_KEY not in str(identity)


# --- rule and noisy-rule ----------------------------------------------------------------------


def test_rule_backend_answers_the_rule_plan() -> None:
    world = unlock_world()
    got = run(RuleBackend().plan(world, [], DESCRIPTION))
    assert got.plan == rule_plan(world, []) and got.subgoal == got.plan[0]
    assert got.backend == "rule" and got.prompt is None


def test_rule_backend_failure_is_a_backend_error() -> None:
    from lgrl_planner.backends.base import BackendError

    with pytest.raises(BackendError, match="no plan"):
        run(RuleBackend().plan(unlock_world(mission="dance a little"), [], DESCRIPTION))


def _noisy(rate: float, seed: int = 0, kinds: tuple[str, ...] = ERROR_KINDS) -> NoisyRuleBackend:
    return NoisyRuleBackend(NoisyConfig(error_rate=rate, seed=seed, kinds=kinds))


def _noisy_text(backend: NoisyRuleBackend, world, history=()) -> str:
    return backend.answer(world, list(history), rule_plan(world, list(history)), ask=1)


def test_noisy_without_errors_is_the_rule_plan_as_text() -> None:
    world = unlock_world()
    got = run(_noisy(0.0).plan(world, [], DESCRIPTION))
    assert got.plan == rule_plan(world, [])
    assert got.backend == "noisy-rule" and "simulated" in got.model
    assert got.raw_completion is not None and "[simulated noisy-rule]" in got.raw_completion
    assert got.prompt is not None and "pick up the purple box" in got.prompt  # what an LLM would be asked


def _worlds(n: int) -> list:
    # Distinct requests: the same situation under other env ids (the draws read the whole world
    # but its step counters, as the cache key does).
    base = unlock_world()
    return [base.model_copy(update={"env_id": f"{base.env_id}-{i}"}) for i in range(n)]


def test_noisy_answers_are_a_function_of_the_cache_key() -> None:
    """The same world at other steps has the same cache key, so it must get the same answer: else
    whichever request filled the cache first would decide what later runs are told."""
    backend, base = _noisy(0.5), unlock_world()
    at_steps = [base.model_copy(update={"step": i, "max_steps": 300 + i}) for i in range(40)]
    assert len({cache_key({}, w, DESCRIPTION, []) for w in at_steps}) == 1
    assert len({_noisy_text(backend, w) for w in at_steps}) == 1
    assert len({_noisy_text(backend, w) for w in _worlds(40)}) > 1


def test_noisy_is_deterministic_and_seeded() -> None:
    worlds = _worlds(40)
    a = [_noisy_text(_noisy(0.5, seed=1), w) for w in worlds]
    assert a == [_noisy_text(_noisy(0.5, seed=1), w) for w in worlds]
    assert a != [_noisy_text(_noisy(0.5, seed=2), w) for w in worlds]


def test_noisy_error_rate_is_what_was_asked() -> None:
    rule_text = "pick up the purple key"
    worlds = _worlds(400)
    backend = _noisy(0.25, kinds=("wrong_colour",))
    wrong = sum(rule_text not in _noisy_text(backend, w).split('"subgoal": ')[1] for w in worlds)
    assert 0.19 <= wrong / len(worlds) <= 0.31


def test_noisy_wrong_colour_is_reasked_and_then_fails_at_full_rate() -> None:
    # Every colour but purple is absent, so the world rejects each wrong colour.
    with pytest.raises(CallFailed) as err:
        run(_noisy(1.0, kinds=("wrong_colour",)).plan(unlock_world(), [], DESCRIPTION))
    assert [e.split(":")[0] for e in err.value.log.errors] == ["answer 1 unusable", "answer 2 unusable"]
    assert "in the known world" in err.value.log.errors[0]


def test_noisy_wrong_object_gets_through_like_a_plausible_llm_error() -> None:
    got = run(_noisy(1.0, kinds=("wrong_object",)).plan(unlock_world(), [], DESCRIPTION))
    assert got.subgoal.text in ("pick up the purple box", "go to the purple door")
    assert got.errors == []  # the world accepts it: nothing tells it from a right answer


def test_noisy_skipped_step_goes_through_the_parser() -> None:
    # Skipping "pick up the purple key" gives "open the purple door", which the world rejects
    # (the door is locked, no key carried): both asks fail the same way.
    with pytest.raises(CallFailed) as err:
        run(_noisy(1.0, kinds=("skipped_step",)).plan(unlock_world(), [], DESCRIPTION))
    assert "must carry the purple key" in err.value.log.errors[0]
    # With the key in hand, skipping "open the purple door" gives "drop the purple key", which
    # parses: a wrong subgoal the world cannot tell from a right one.
    carrying = unlock_world(carrying={"type": "key", "color": "purple"})
    history = [make_subgoal("pick_up", "key", "purple")]
    plan = rule_plan(carrying, history)
    assert [s.text for s in plan[:2]] == ["open the purple door", "drop the purple key"]
    got = run(_noisy(1.0, kinds=("skipped_step",)).plan(carrying, history, DESCRIPTION))
    assert got.subgoal == plan[1] and got.plan == plan[1:]


def test_noisy_unparseable_triggers_the_reask() -> None:
    with pytest.raises(CallFailed) as err:
        run(_noisy(1.0, kinds=("unparseable",)).plan(unlock_world(), [], DESCRIPTION))
    assert len(err.value.log.completions) == 2


def test_noisy_config_is_checked() -> None:
    with pytest.raises(ValueError, match="error_rate"):
        NoisyConfig(error_rate=1.5)
    with pytest.raises(ValueError, match="kinds"):
        NoisyConfig(kinds=("typo",))
    assert _noisy(0.2, seed=3).cache_identity()["model"] == "simulated-noisy-rule(error_rate=0.2,seed=3)"


def test_settings_secret_stays_secret(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DEEPSEEK_API_KEY", TEST_KEY)
    config = preset_config("deepseek", Settings())
    assert TEST_KEY not in repr(config) and isinstance(config.api_key, SecretStr)
