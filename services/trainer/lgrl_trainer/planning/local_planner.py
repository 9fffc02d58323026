"""The rule-based planner in-process: the Planner interface without the planner service.

Same answers as the service's `rule` backend (both call lgrl_planner.backends.rule.rule_plan),
without HTTP, cache or traces; for scripted evaluation and for training runs that need no
service. A request naming another backend fails as its own item, as the service would.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Sequence

from lgrl_planner.backends.rule import DEFAULT_RULES, NoPlanError, RuleOptions, UnsupportedMissionPlan, rule_plan
from lgrl_shared.missions import unsupported_detail
from lgrl_shared.schemas import NO_PLAN_ERROR, UNSUPPORTED_MISSION_ERROR, PlanError, PlanRequest, PlanResponse

BACKEND = "rule"


class LocalPlanner:
    """lgrl_trainer.planning.interface.Planner over rule_plan; counts the requests it answered."""

    def __init__(self, options: RuleOptions = DEFAULT_RULES) -> None:
        self.requests = 0
        self.options = options  # the rule set's options (lgrl_planner.backends.rule)

    def plan_batch(self, requests: Sequence[PlanRequest]) -> list[PlanResponse | PlanError]:
        return [self._plan_one(req) for req in requests]

    def _plan_one(self, req: PlanRequest) -> PlanResponse | PlanError:
        self.requests += 1
        if req.backend not in (None, BACKEND):
            return PlanError(
                error="unknown_backend",
                detail=f"the in-process planner has only the {BACKEND!r} backend, not {req.backend!r}; "
                "use --planner-url for the service's other backends",
                status=400,
            )
        start = time.perf_counter()
        try:
            plan = rule_plan(req.world, req.history, self.options)
        except UnsupportedMissionPlan as exc:
            return PlanError(error=UNSUPPORTED_MISSION_ERROR, detail=unsupported_detail(exc.unsupported), status=422)
        except NoPlanError as exc:
            # The service's answer to the same world, so EnvSlots counts it as a no-plan answer,
            # not as a failed decision.
            return PlanError(error=NO_PLAN_ERROR, detail=exc.reason, status=502)
        latency_ms = (time.perf_counter() - start) * 1000.0
        return PlanResponse(
            subgoal=plan[0],
            plan=plan,
            backend=BACKEND,
            cached=False,
            trace_id=uuid.uuid4().hex,
            latency_ms=latency_ms,
        )

    def close(self) -> None:
        """Nothing to release; here for the Planner interface."""


def run_rule_options(settings: dict) -> RuleOptions:
    """The rule options a run trained with, from its run.json settings (runs from before the
    options had the defaults)."""
    return RuleOptions(door_subgoals=settings.get("door_subgoals", DEFAULT_RULES.door_subgoals),
                       approach=settings.get("approach_subgoals", DEFAULT_RULES.approach))
