"""The backend chain: the configured backend first, then its fallbacks, the rule backend last.

A backend that fails (BackendError: HTTP errors after retries, an answer still unusable after the
re-ask, the chain's deadline) hands the decision to the next one; the result says which backend
answered, what each one before it failed with, and carries one record per backend tried, so a
trace shows failed attempts as fully as the used one. The rule backend always answers last and
runs even when the deadline is spent, since it needs no network and answers in microseconds.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

from lgrl_shared.schemas import Subgoal, WorldState

from lgrl_planner.backends.base import DECISION_DEADLINE, Backend, BackendAnswer, BackendError, NoPlan
from lgrl_planner.backends.dialogue import CallLog
from lgrl_planner.backends.noisy import NOISY_BACKEND, NoisyConfig, NoisyRuleBackend
from lgrl_planner.backends.openai_compat import OpenAICompatBackend
from lgrl_planner.backends.presets import PRESETS, chat_config
from lgrl_planner.backends.rule import backend_identity
from lgrl_planner.backends.rule_backend import RULE_BACKEND, RuleBackend
from lgrl_planner.prompts import PROMPT_VERSION
from lgrl_planner.settings import NO_FALLBACK, Settings

logger = logging.getLogger(__name__)

KNOWN_BACKENDS: tuple[str, ...] = (RULE_BACKEND, NOISY_BACKEND, *PRESETS)


class Fallback(NamedTuple):
    """A backend that was tried and failed before the one that answered."""

    backend: str
    error: str


@dataclass
class ChainResult:
    answer: BackendAnswer
    answered_by: str
    fallbacks: list[Fallback] = field(default_factory=list)
    retries: int = 0  # HTTP retries of every backend tried
    attempts: list[dict[str, Any]] = field(default_factory=list)  # one record per backend tried, in order

    @property
    def prompt_tokens(self) -> int:
        return sum(a["prompt_tokens"] for a in self.attempts)

    @property
    def completion_tokens(self) -> int:
        return sum(a["completion_tokens"] for a in self.attempts)


class ChainExhausted(BackendError):
    """Every backend of the chain failed, the rule backend included (e.g. a mission it cannot
    plan for); `fallbacks`, `errors` and `attempts` say what each one did."""

    def __init__(self, fallbacks: list[Fallback], attempts: list[dict[str, Any]], no_plan: bool = False) -> None:
        last = fallbacks[-1]
        super().__init__("chain", f"every backend failed; last {last.backend}: {last.error}")
        self.no_plan = no_plan
        """the last backend (the rule planner) found no plan for the world: an answer, not a fault"""
        self.fallbacks = fallbacks
        self.errors = [f"{f.backend}: {f.error}" for f in fallbacks]
        self.attempts = attempts


def _answer_record(answer: BackendAnswer) -> dict[str, Any]:
    return {
        "backend": answer.backend,
        "model": answer.model,
        "ok": True,
        "error": None,
        "status": None,
        "prompt": answer.prompt,
        "raw_completion": answer.raw_completion,
        "reasoning": answer.reasoning,
        "prompt_tokens": answer.prompt_tokens,
        "completion_tokens": answer.completion_tokens,
        "retries": answer.retries,
        "errors": list(answer.errors),
    }


def _failure_record(backend: Backend, error: str, exc: BaseException) -> dict[str, Any]:
    log: CallLog = getattr(exc, "log", None) or CallLog()
    return {
        "backend": backend.name,
        "model": backend.cache_identity().get("model"),
        "ok": False,
        "error": error,
        "status": getattr(exc, "status", None),
        "prompt": log.prompt,
        "raw_completion": log.raw_completion,
        "reasoning": log.reasoning,
        "prompt_tokens": log.prompt_tokens,
        "completion_tokens": log.completion_tokens,
        "retries": log.retries,
        "errors": list(log.errors),
    }


class BackendChain:
    """Backends tried in order; the rule backend (`rule`, default RuleBackend()) is appended if it
    is not already last, unless `rule_last` is False (settings `fallbacks=none`: a model measured
    alone, its failures shown)."""

    def __init__(self, backends: Sequence[Backend], *, deadline_s: float = 60.0, rule_last: bool = True,
                 rule: Backend | None = None) -> None:
        rule = rule or RuleBackend()
        chain = [b for b in backends if b.name != RULE_BACKEND]
        if not rule_last and not chain:
            chain = [rule]  # `--backend rule --fallbacks none` is still the rule backend
        self.backends: list[Backend] = [*chain, rule] if rule_last else chain
        self.rule = rule
        self.deadline_s = deadline_s

    @property
    def names(self) -> list[str]:
        return [b.name for b in self.backends]

    @property
    def primary(self) -> Backend:
        return self.backends[0]

    @property
    def is_local(self) -> bool:
        """Every backend of the chain is local (marked `local = True`: no network, sub-millisecond
        answers), so a duplicate decision costs less than coordinating one across processes."""
        return all(getattr(b, "local", False) for b in self.backends)

    def cache_identity(self) -> dict[str, Any]:
        """The primary backend's identity and the prompt version (the backend's own, if it has
        one: LLM backends choose theirs by setting): what a cached answer is keyed on."""
        identity = {"prompt_version": PROMPT_VERSION, **self.primary.cache_identity()}
        if self.primary is not self.rule and self.rule.cache_identity() != backend_identity():
            identity["fallback_rule"] = self.rule.cache_identity()  # its answers are cached too
        return identity

    async def plan(self, world: WorldState, history: Sequence[Subgoal], description: str) -> ChainResult:
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.deadline_s
        fallbacks: list[Fallback] = []
        attempts: list[dict[str, Any]] = []
        no_plan = False
        for backend in self.backends:
            last = backend is self.backends[-1] and backend.name == RULE_BACKEND
            try:
                answer = await self._ask(backend, world, history, description, None if last else deadline - loop.time())
            except Exception as exc:
                if last and not isinstance(exc, BackendError):
                    raise  # a bug in the last resort must surface, not be reported as a failed decision
                error = self._reason(exc)
                if not isinstance(exc, BackendError):
                    logger.exception("backend %s raised unexpectedly; falling back", backend.name)
                else:  # a backend's "no plan" is an answer about the world, not a fault
                    logger.log(logging.INFO if isinstance(exc, NoPlan) else logging.WARNING,
                               "backend %s failed, falling back: %s", backend.name, error)
                fallbacks.append(Fallback(backend.name, error))
                attempts.append(_failure_record(backend, error, exc))
                no_plan = isinstance(exc, NoPlan)
                continue
            attempts.append(_answer_record(answer))
            return ChainResult(
                answer=answer,
                answered_by=backend.name,
                fallbacks=fallbacks,
                retries=sum(a["retries"] for a in attempts),
                attempts=attempts,
            )
        raise ChainExhausted(fallbacks, attempts, no_plan=no_plan)

    async def _ask(
        self, backend: Backend, world: WorldState, history: Sequence[Subgoal], description: str, remaining: float | None
    ) -> BackendAnswer:
        if remaining is None:
            return await backend.plan(world, history, description)
        if remaining <= 0:
            raise TimeoutError(f"skipped: the chain's deadline of {self.deadline_s:g}s was spent")
        token = DECISION_DEADLINE.set(asyncio.get_running_loop().time() + remaining)
        try:
            async with asyncio.timeout(remaining):  # the hard stop, should the backend overrun
                return await backend.plan(world, history, description)
        finally:
            DECISION_DEADLINE.reset(token)

    def _reason(self, exc: BaseException) -> str:
        if isinstance(exc, TimeoutError):
            return str(exc) or f"the chain's deadline of {self.deadline_s:g}s passed"
        if isinstance(exc, BackendError):
            return str(exc).removeprefix(f"{exc.backend}: ")
        return f"unexpected {type(exc).__name__}: {exc}"

    async def aclose(self) -> None:
        for backend in self.backends:
            await backend.aclose()


def _maker(name: str, settings: Settings) -> Callable[[], Backend]:
    """A constructor of backend `name`, its configuration checked now: ValueError naming the
    known backends, or saying which key is missing."""
    if name == RULE_BACKEND:
        return lambda: RuleBackend(settings.rule_options())
    if name == NOISY_BACKEND:
        noisy = NoisyConfig(error_rate=settings.noisy_error_rate, seed=settings.noisy_seed,
                            rules=settings.rule_options())
        return lambda: NoisyRuleBackend(noisy)
    if name in PRESETS:
        chat = chat_config(name, settings)
        return lambda: OpenAICompatBackend(chat)
    raise ValueError(f"unknown backend {name!r}; known backends: {', '.join(KNOWN_BACKENDS)}")


def make_backend(name: str, settings: Settings) -> Backend:
    """One backend by name; ValueError if the name is unknown or its configuration is incomplete."""
    return _maker(name, settings)()


def build_chain(settings: Settings, override: str | None = None) -> BackendChain:
    """The chain `override or settings.backend`, then settings.fallbacks, then the rule backend.
    The chain ends at the rule backend wherever it stands (a primary `rule` is a chain of one).
    Every name is checked before any client is made, so a bad one leaves nothing open."""
    rule_last = settings.fallbacks != [NO_FALLBACK]
    names = list(dict.fromkeys([override or settings.backend, *settings.fallbacks]))
    names = [n for n in names if n != NO_FALLBACK]
    if RULE_BACKEND in names:
        names = names[: names.index(RULE_BACKEND)]
    makers = [_maker(name, settings) for name in names]
    return BackendChain([make() for make in makers], deadline_s=settings.total_deadline_s, rule_last=rule_last,
                        rule=RuleBackend(settings.rule_options()))
