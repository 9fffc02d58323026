"""The rule-based planner as a Backend: the default and the last fallback of every chain.

It wraps the pure `rule_plan(world, history)` (backends/rule.py); it needs no prompt, no network
and no description, and answers in microseconds, so the chain can always afford it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from lgrl_shared.schemas import Subgoal, WorldState

from lgrl_planner.backends.base import BackendAnswer, NoPlan
from lgrl_planner.backends.rule import DEFAULT_RULES, RuleOptions, backend_identity, rule_plan

RULE_BACKEND = "rule"


def plan_or_fail(world: WorldState, history: Sequence[Subgoal], backend: str,
                 options: RuleOptions = DEFAULT_RULES) -> list[Subgoal]:
    """The rule plan (non-empty), or BackendError on behalf of `backend`."""
    try:
        plan = rule_plan(world, list(history), options)
    except ValueError as exc:  # NoPlanError, or a world it cannot plan on (no known grid)
        raise NoPlan(backend, f"no plan: {exc}") from exc
    if not plan:
        raise NoPlan(backend, "no plan: the rule planner returned an empty plan")
    return plan


class RuleBackend:
    name = RULE_BACKEND
    local = True  # no network, microseconds: see BackendChain.is_local

    def __init__(self, options: RuleOptions = DEFAULT_RULES) -> None:
        self.options = options

    def cache_identity(self) -> dict[str, Any]:
        # No prompt: the rule set's version (and options) identifies its answers, not the prompt version.
        return backend_identity(self.options)

    async def plan(self, world: WorldState, history: Sequence[Subgoal], description: str) -> BackendAnswer:
        plan = plan_or_fail(world, history, self.name, self.options)
        return BackendAnswer(subgoal=plan[0], plan=plan, backend=self.name)

    async def aclose(self) -> None:
        return None
