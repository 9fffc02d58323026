"""Structured output: the response_format of each mode and server dialect, the cache key that
includes the mode and the prompt, the compact prompt, and a server that refuses the field (HTTP
400 from the scripted fake server: the shape of a remote API's refusal) asked again without it."""

from __future__ import annotations

import asyncio
import random

import pytest

from lgrl_shared.grammar import make_subgoal

from lgrl_planner.backends.chain import build_chain
from lgrl_planner.backends.dialogue import ContextOverflow
from lgrl_planner.backends.openai_compat import OpenAICompatBackend
from lgrl_planner.backends.presets import chat_config as preset_config
from lgrl_planner.backends.structured import response_format, resolve_mode
from lgrl_planner.prompts import COMPACT_PROMPT_VERSION, PROMPT_VERSION, render
from lgrl_planner.settings import Settings

try:
    from .conftest_fake import DESCRIPTION, _openai_server_session, openai_server, unlock_world
    from .fake_openai import FakeOpenAI, answer, http_error
except ImportError:  # tests/planner is not a package
    from conftest_fake import DESCRIPTION, _openai_server_session, openai_server, unlock_world
    from fake_openai import FakeOpenAI, answer, http_error

__all__ = ["_openai_server_session", "openai_server"]

OPTIONS = ["go to the purple key", "pick up the purple key"]


def test_modes_and_dialects() -> None:
    assert response_format("off", "openai", OPTIONS, with_reasoning=False) is None
    assert response_format("json_object", "openai", OPTIONS, with_reasoning=False) == {"type": "json_object"}
    openai = response_format("json_schema", "openai", OPTIONS, with_reasoning=False)
    assert openai["type"] == "json_schema" and openai["json_schema"]["strict"] is True
    assert openai["json_schema"]["schema"]["properties"]["subgoal"]["enum"] == OPTIONS
    llama = response_format("json_schema", "llama.cpp", OPTIONS, with_reasoning=True)
    assert llama["type"] == "json_object" and list(llama["schema"]["properties"]) == ["reasoning", "subgoal"]
    # an empty enum would admit no answer at all: JSON mode instead
    assert response_format("json_schema", "openai", [], with_reasoning=False) == {"type": "json_object"}
    assert resolve_mode("auto", "json_object") == "json_object" and resolve_mode("off", "json_schema") == "off"
    with pytest.raises(ValueError):
        resolve_mode("yaml", "json_schema")


def test_presets_resolve_auto() -> None:
    s = Settings(deepseek_api_key="k", openai_api_key="k")
    assert preset_config("deepseek", s).structured_output == "json_object"
    assert preset_config("openai", s).structured_output == "json_schema"
    local = preset_config("local", s)
    assert (local.structured_output, local.dialect, local.prompt_version) == ("json_schema", "llama.cpp", COMPACT_PROMPT_VERSION)
    off = preset_config("local", Settings(structured_output="off", prompt_version=PROMPT_VERSION))
    assert (off.structured_output, off.prompt_version) == ("off", PROMPT_VERSION)


def test_cache_identity_includes_mode_and_prompt() -> None:
    keys = {
        (mode, prompt): build_chain(Settings(backend="local", structured_output=mode, prompt_version=prompt)).cache_identity()
        for mode in ("auto", "json_schema", "json_object", "off") for prompt in (PROMPT_VERSION, COMPACT_PROMPT_VERSION)
    }
    assert keys[("json_schema", PROMPT_VERSION)]["structured_output"] == "json_schema"
    assert keys[("off", COMPACT_PROMPT_VERSION)]["prompt_version"] == COMPACT_PROMPT_VERSION
    # auto is json_schema for the local server; every other pair is keyed apart
    assert keys[("auto", PROMPT_VERSION)] == keys[("json_schema", PROMPT_VERSION)]
    assert len({str(sorted(v.items())) for v in keys.values()}) == 6


def test_settings_reject_unknown_mode_and_prompt() -> None:
    with pytest.raises(ValueError):
        Settings(structured_output="yaml")
    with pytest.raises(ValueError):
        Settings(prompt_version="lgrl-prompt-v99")


def test_compact_prompt_lists_options_and_is_short() -> None:
    world = unlock_world()
    long = render(world, [], DESCRIPTION)
    compact = render(world, [], DESCRIPTION, version=COMPACT_PROMPT_VERSION, options=OPTIONS, json_answer=True)
    assert "Options: go to the purple key; pick up the purple key" in compact[1]["content"]
    assert '{"subgoal"' in compact[1]["content"]
    assert sum(len(m["content"]) for m in compact) * 3 < sum(len(m["content"]) for m in long)


def test_no_fallback_chain_ends_at_the_model() -> None:
    chain = build_chain(Settings(backend="local", fallbacks="none"))
    assert chain.names == ["local"]
    assert build_chain(Settings(backend="local")).names == ["local", "rule"]
    with pytest.raises(ValueError):
        Settings(fallbacks="none,rule")


def _backend(fake: FakeOpenAI, mode: str) -> OpenAICompatBackend:
    s = Settings(compat_base_url=fake.base_url, structured_output=mode, max_retries=0)
    return OpenAICompatBackend(preset_config("openai-compatible", s), rng=random.Random(0))


async def _plan_twice(backend: OpenAICompatBackend, once: bool = False):
    try:
        first = await backend.plan(unlock_world(), [], DESCRIPTION)
        second = None if once else await backend.plan(unlock_world(), [], DESCRIPTION)
        return first, second
    finally:
        await backend.aclose()


def test_schema_sent_with_the_worlds_valid_subgoals(openai_server: FakeOpenAI) -> None:
    openai_server.script(answer('{"reasoning": "key first", "subgoal": "pick up the purple key"}'))
    got, _ = asyncio.run(_plan_twice(_backend(openai_server, "json_schema"), once=True))
    assert got.subgoal.text == "pick up the purple key"
    enum = openai_server.bodies[0]["response_format"]["json_schema"]["schema"]["properties"]["subgoal"]["enum"]
    assert "pick up the purple key" in enum and "open the purple door" not in enum  # locked, no key carried


@pytest.mark.parametrize("status", [400, 422])
def test_refused_response_format_is_dropped_once(openai_server: FakeOpenAI, status: int) -> None:
    openai_server.script(
        http_error(status, error="response_format is not supported"),
        answer("Subgoal: pick up the purple key"),
        answer("Subgoal: pick up the purple key"),
    )
    first, second = asyncio.run(_plan_twice(_backend(openai_server, "json_schema")))
    assert first.subgoal.text == second.subgoal.text == "pick up the purple key"
    bodies = openai_server.bodies
    assert len(bodies) == 3 and "response_format" in bodies[0]
    assert "response_format" not in bodies[1] and "response_format" not in bodies[2]  # detected once
    assert first.retries == 0 and any("refused by the server" in e and f"HTTP {status}" in e for e in first.errors)
    assert not second.errors


def test_500_naming_response_format_is_a_refusal(openai_server: FakeOpenAI) -> None:
    # llama-cpp-python's server: its validation error of the field escapes as a 500 that names it
    openai_server.script(
        http_error(500, error="1 validation error: {'loc': ('body', 'response_format', 'type')}"),
        answer("Subgoal: pick up the purple key"),
        http_error(500, error="out of memory"),
    )
    backend = _backend(openai_server, "json_schema")
    with pytest.raises(Exception) as err:  # the second call's plain 500 is a fault, not a refusal
        asyncio.run(_plan_twice(backend))
    assert "response_format" in openai_server.bodies[0] and "response_format" not in openai_server.bodies[1]
    assert "out of memory" in str(err.value)


def test_a_400_that_fails_without_response_format_too_keeps_the_field(openai_server: FakeOpenAI) -> None:
    # a 400 for another part of the request: no refusal of the field
    bad_value = "Invalid value for 'top_p': expected a number between 0 and 1"
    openai_server.script(
        http_error(400, error=bad_value),
        http_error(400, error=bad_value),
        answer('{"reasoning": "key first", "subgoal": "pick up the purple key"}'),
    )
    backend = _backend(openai_server, "json_schema")

    async def two_decisions():
        try:
            with pytest.raises(Exception) as err:
                await backend.plan(unlock_world(), [], DESCRIPTION)
            return err.value, await backend.plan(unlock_world(), [], DESCRIPTION)
        finally:
            await backend.aclose()

    err, second = asyncio.run(two_decisions())
    assert "Invalid value for 'top_p'" in str(err)
    bodies = openai_server.bodies
    assert "response_format" in bodies[0] and "response_format" not in bodies[1]
    assert "response_format" in bodies[2] and backend.structured_output == "json_schema"
    assert second.subgoal.text == "pick up the purple key" and not second.errors


TOO_LONG = "This model's maximum context length is 2048 tokens. However, you requested 2380 tokens"
HISTORY_8 = [make_subgoal(verb, "key", "purple") for verb in ("go_to", "pick_up", "drop")] * 2 + [
    make_subgoal("go_to", "key", "purple"), make_subgoal("pick_up", "key", "purple")]


def _user_text(body: dict) -> str:
    return body["messages"][1]["content"]


def test_a_prompt_past_the_context_is_asked_with_fewer_previous_subgoals(openai_server: FakeOpenAI) -> None:
    # llama.cpp's answer to a prompt past the model's context: the field stays, the history shrinks
    openai_server.script(
        http_error(400, error=TOO_LONG),
        http_error(400, error=TOO_LONG),
        answer('{"reasoning": "key first", "subgoal": "pick up the purple key"}'),
    )
    backend = _backend(openai_server, "json_schema")

    async def plan():
        try:
            return await backend.plan(unlock_world(), HISTORY_8, DESCRIPTION)
        finally:
            await backend.aclose()

    got = asyncio.run(plan())
    bodies = openai_server.bodies
    assert len(bodies) == 3 and all("response_format" in b for b in bodies)
    assert "\n1. go to the purple key\n" in _user_text(bodies[0]) and "not shown" not in _user_text(bodies[0])
    assert "(4 earlier subgoals not shown)\n5. pick up the purple key\n6. drop the purple key\n" in _user_text(bodies[1])
    assert "(6 earlier subgoals not shown)\n7. go to the purple key\n8. pick up the purple key\n" in _user_text(bodies[2])
    assert got.subgoal.text == "pick up the purple key" and backend.structured_output == "json_schema"
    assert [e.split(";")[-1].strip() for e in got.errors] == [
        "asking again with the last 4 of 8 previous subgoals", "asking again with the last 2 of 8 previous subgoals"]
    assert "did not fit the model's context" in got.errors[0] and "maximum context length" in got.errors[0]
    assert got.prompt is not None and "(6 earlier subgoals not shown)" in got.prompt


def test_a_prompt_too_long_without_any_history_fails_at_once(openai_server: FakeOpenAI) -> None:
    openai_server.script(http_error(400, error=TOO_LONG))
    backend = _backend(openai_server, "json_schema")
    with pytest.raises(ContextOverflow) as err:
        asyncio.run(_plan_twice(backend, once=True))
    assert "maximum context length" in str(err.value) and err.value.status == 400
    assert len(openai_server.bodies) == 1 and backend.structured_output == "json_schema"


def test_other_400_still_fails(openai_server: FakeOpenAI) -> None:
    openai_server.script(http_error(400, error="bad request"), http_error(400, error="bad request"))
    backend = _backend(openai_server, "off")
    with pytest.raises(Exception) as err:
        asyncio.run(_plan_twice(backend))
    assert "HTTP 400" in str(err.value) and len(openai_server.bodies) == 1
