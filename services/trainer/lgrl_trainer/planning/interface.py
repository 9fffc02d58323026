"""The one interface the trainer's loops use to get subgoals, local or over HTTP.

Implementations: `lgrl_trainer.planning.local_planner.LocalPlanner` (the rule backend in-process) and
`lgrl_trainer.planning.planner_client.HttpPlanner` (the planner service's `/v1/plan/batch`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

from lgrl_shared.schemas import PlanError, PlanRequest, PlanResponse


class Planner(Protocol):
    def plan_batch(self, requests: Sequence[PlanRequest]) -> list[PlanResponse | PlanError]:
        """One result per request, in order; a failed item is a PlanError, the others still answer."""
        ...

    def close(self) -> None: ...
