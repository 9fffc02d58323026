"""Structured output: the `response_format` a chat-completions request carries, by mode and server.

Modes (setting `structured_output`, LGRL_PLANNER_STRUCTURED_OUTPUT):
- `json_schema`: a JSON schema whose `subgoal` is an enum of the subgoals valid in this world
  (lgrl_shared.subgoal_space), so a server that enforces schemas cannot return an invalid one;
- `json_object`: JSON mode (any JSON object; the prompt says which), what DeepSeek offers;
- `off`: no response_format, free text;
- `auto`: what the preset's server is known to take (`Preset.auto_structured`).

Servers name the schema differently, hence a dialect per preset:
- `openai` (OpenAI structured outputs, vLLM, llama.cpp's own llama-server):
  {"type": "json_schema", "json_schema": {"name", "strict": true, "schema"}};
- `llama.cpp` (llama-cpp-python's server, which knows only "text" and "json_object"; llama-server
  reads it too): {"type": "json_object", "schema": ...}.

A server that rejects the field anyway is handled by the client (openai_compat): asked again
once without it, and never sent it again.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

StructuredMode = Literal["auto", "json_schema", "json_object", "off"]
STRUCTURED_MODES: tuple[str, ...] = ("auto", "json_schema", "json_object", "off")
Dialect = Literal["openai", "llama.cpp"]

SCHEMA_NAME = "next_subgoal"
# The long prompt asks for reasoning first; bounded so a small model cannot ramble to max_tokens.
REASONING_MAX_CHARS = 400


def resolve_mode(mode: str, auto: str) -> str:
    """The mode a backend uses: `mode`, or the preset's `auto` choice when mode is auto."""
    if mode not in STRUCTURED_MODES:
        raise ValueError(f"unknown structured output mode {mode!r}; choose one of {', '.join(STRUCTURED_MODES)}")
    return auto if mode == "auto" else mode


def subgoal_schema(options: Sequence[str], *, with_reasoning: bool, dialect: Dialect) -> dict[str, Any]:
    """The JSON schema of one answer: optional reasoning first (so a model reasons before it
    commits), then `subgoal`, one of `options`."""
    properties: dict[str, Any] = {}
    if with_reasoning:
        reasoning: dict[str, Any] = {"type": "string"}
        if dialect == "llama.cpp":  # OpenAI's strict mode takes no maxLength
            reasoning["maxLength"] = REASONING_MAX_CHARS
        properties["reasoning"] = reasoning
    properties["subgoal"] = {"type": "string", "enum": list(options)}
    return {"type": "object", "properties": properties, "required": list(properties), "additionalProperties": False}


def response_format(
    mode: str, dialect: Dialect, options: Sequence[str], *, with_reasoning: bool
) -> dict[str, Any] | None:
    """The request's `response_format` for a resolved `mode`, or None to send none.

    With no valid subgoal to offer, a schema would be an empty enum that no answer satisfies:
    then JSON mode is asked for instead, and the answer is checked (and rejected) as usual."""
    if mode == "off":
        return None
    if mode == "json_object" or not options:
        return {"type": "json_object"}
    schema = subgoal_schema(options, with_reasoning=with_reasoning, dialect=dialect)
    if dialect == "llama.cpp":
        return {"type": "json_object", "schema": schema}
    return {"type": "json_schema", "json_schema": {"name": SCHEMA_NAME, "strict": True, "schema": schema}}
