"""One question to a text planner, and at most one re-ask: shared by every backend that answers in
text (the OpenAI-compatible client, the simulated noisy planner).

The answer goes through `prompts.parse_answer`; an unusable one (empty, cut off, no final subgoal,
a subgoal the grammar or the world rejects) is re-asked once with the parser's reason. The re-ask
sends back only the answer's `content`: a reasoning model's separate reasoning is recorded, never
sent back. A prompt the server finds longer than the model's context is asked again with fewer of
the previous subgoals shown (ContextOverflow). Everything that happened is kept in a CallLog,
which a failure carries too, so the service can trace failed attempts as completely as used ones.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field

from lgrl_shared.grammar import SubgoalParseError
from lgrl_shared.schemas import Subgoal, WorldState

from lgrl_planner.backends.base import BackendAnswer, BackendError
from lgrl_planner.prompts import PROMPT_VERSION, Message, ParsedAnswer, parse_answer, prompt_text, reask_message, render


@dataclass(frozen=True)
class Completion:
    """One answer of a text planner."""

    text: str
    reasoning: str | None = None
    finish_reason: str | None = None
    prompt_tokens: int = 0
    completion_tokens: int = 0


@dataclass
class CallLog:
    """What one backend call did, whether it ends in an answer or an error."""

    prompt: str | None = None
    completions: list[str] = field(default_factory=list)
    reasonings: list[str] = field(default_factory=list)
    prompt_tokens: int = 0
    completion_tokens: int = 0
    retries: int = 0
    errors: list[str] = field(default_factory=list)

    def add(self, completion: Completion) -> None:
        self.completions.append(completion.text)
        if completion.reasoning:
            self.reasonings.append(completion.reasoning)
        self.prompt_tokens += completion.prompt_tokens
        self.completion_tokens += completion.completion_tokens

    @staticmethod
    def _joined(parts: list[str]) -> str | None:
        if not parts:
            return None
        if len(parts) == 1:
            return parts[0]
        return "\n\n".join(f"[answer {i}]\n{p}" for i, p in enumerate(parts, start=1))

    @property
    def raw_completion(self) -> str | None:
        return self._joined(self.completions)

    @property
    def reasoning(self) -> str | None:
        return self._joined(self.reasonings)


class CallFailed(BackendError):
    """A BackendError that carries the CallLog of the failed call."""

    def __init__(self, backend: str, message: str, log: CallLog, *, status: int | None = None, retryable: bool = False) -> None:
        super().__init__(backend, message, status=status, retryable=retryable)
        self.log = log


class ContextOverflow(CallFailed):
    """The server refused the prompt as longer than the model's context: the same question with
    fewer previous subgoals in it may fit."""


# `complete(messages, log)` returns one answer or raises CallFailed; it records its own retries and
# transport errors in `log`.
Complete = Callable[[list[Message], CallLog], Awaitable[Completion]]


def _answer(parsed: ParsedAnswer, log: CallLog, backend: str, model: str | None) -> BackendAnswer:
    return BackendAnswer(
        subgoal=parsed.subgoal,
        plan=parsed.plan,
        backend=backend,
        model=model,
        prompt=log.prompt,
        raw_completion=log.raw_completion,
        # A reasoning model's own reasoning wins over the reasoning written in the answer.
        reasoning=log.reasoning or parsed.reasoning,
        prompt_tokens=log.prompt_tokens,
        completion_tokens=log.completion_tokens,
        retries=log.retries,
        errors=list(log.errors),
    )


async def converse(
    complete: Complete,
    world: WorldState,
    history: Sequence[Subgoal],
    description: str,
    *,
    backend: str,
    model: str | None,
    version: str = PROMPT_VERSION,
    options: Sequence[str] = (),
    json_answer: bool = False,
) -> BackendAnswer:
    """Ask once, re-ask once if the answer is unusable; BackendAnswer or CallFailed. `version`,
    `options` and `json_answer` shape the prompt (prompts.render).

    A prompt past the model's context (ContextOverflow) is asked again with only the later half of
    the previous subgoals shown, until it fits or none is left: a long episode's history grows
    with every decision, while the situation it asks about is in the environment description."""
    log = CallLog()
    limit: int | None = None
    while True:
        messages = render(world, history, description, version=version, options=options, json_answer=json_answer,
                          history_limit=limit)
        try:
            return await _ask_twice(complete, messages, world, log, backend=backend, model=model, version=version)
        except ContextOverflow as exc:
            shown = len(history) if limit is None else limit
            if shown == 0:
                raise
            limit = shown // 2
            log.errors.append(f"the prompt did not fit the model's context ({exc}); "
                              f"asking again with the last {limit} of {len(history)} previous subgoals")


async def _ask_twice(
    complete: Complete, messages: list[Message], world: WorldState, log: CallLog, *, backend: str, model: str | None,
    version: str,
) -> BackendAnswer:
    log.prompt = prompt_text(messages)
    for ask in (1, 2):
        completion = await complete(messages, log)
        log.add(completion)
        try:
            return _answer(parse_answer(completion.text, world, completion.finish_reason), log, backend, model)
        except SubgoalParseError as exc:
            reason = exc.reason
            log.errors.append(f"answer {ask} unusable: {reason}")
        if ask == 1:
            # Only `content` goes back, never a reasoning model's reasoning.
            messages = [*messages, {"role": "assistant", "content": completion.text}, reask_message(reason, version)]
            log.prompt = prompt_text(messages)
    raise CallFailed(backend, f"no usable answer after one re-ask: {reason}", log)
