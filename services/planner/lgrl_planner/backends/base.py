"""The small interface every planner backend implements, and what one answer carries.

A backend turns (world, history, description) into the next subgoal and the remaining plan.
It records what it did (prompt, raw completion, reasoning, tokens, retries, errors) so the
service can write a complete trace, whether the answer is used or not.
"""

from __future__ import annotations

from collections.abc import Sequence
from contextvars import ContextVar
from dataclasses import dataclass, field
from typing import Any, Protocol

from lgrl_shared.schemas import Subgoal, WorldState


DECISION_DEADLINE: ContextVar[float | None] = ContextVar("decision_deadline", default=None)
"""The event-loop time at which the chain stops waiting for the backend it is asking (set by
BackendChain). A backend that retries ends its own retries a little before it, so that it fails
with its errors in hand (they go into the trace) instead of being cancelled without them."""
DEADLINE_MARGIN_S = 0.05


class BackendError(RuntimeError):
    """A backend could not give a usable answer; `retryable` says whether trying again may help."""

    def __init__(self, backend: str, message: str, *, status: int | None = None, retryable: bool = False) -> None:
        super().__init__(f"{backend}: {message}" + (f" (HTTP {status})" if status else ""))
        self.backend = backend
        self.status = status
        self.retryable = retryable


class NoPlan(BackendError):
    """The backend read the world and found no plan for it: an answer about the world, not a fault."""


@dataclass
class BackendAnswer:
    subgoal: Subgoal
    plan: list[Subgoal]
    backend: str
    model: str | None = None
    prompt: str | None = None
    raw_completion: str | None = None
    reasoning: str | None = None
    prompt_tokens: int = 0
    completion_tokens: int = 0
    retries: int = 0
    errors: list[str] = field(default_factory=list)


class Backend(Protocol):
    name: str
    # Optional class attribute `local = True`: the backend calls no network and answers in well
    # under a millisecond (BackendChain.is_local); anything without it counts as remote.

    def cache_identity(self) -> dict[str, Any]:
        """Everything besides the prompt inputs that changes the answer: backend name, model,
        decoding parameters, prompt version. Part of the cache key."""
        ...

    async def plan(self, world: WorldState, history: Sequence[Subgoal], description: str) -> BackendAnswer:
        """Next subgoal and remaining plan, or BackendError."""
        ...

    async def aclose(self) -> None: ...
