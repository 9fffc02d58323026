"""EnvSlots at a planning boundary: planner errors and "no plan" answers."""

from __future__ import annotations

import logging
from collections.abc import Sequence

import pytest

from lgrl_shared.schemas import NO_PLAN_ERROR, PlanError, PlanRequest
from lgrl_trainer.rl.vec_env import EnvSlots


class _Refusing:
    """A planner that answers every request with the same PlanError."""

    def __init__(self, error: str) -> None:
        self.error = error

    def plan_batch(self, requests: Sequence[PlanRequest]) -> list[PlanError]:
        return [PlanError(error=self.error, detail="there is no purple box in the world", status=502) for _ in requests]


@pytest.mark.parametrize(("error", "level", "counted"), [(NO_PLAN_ERROR, logging.INFO, "no_plan"),
                                                         ("no backend could answer", logging.WARNING, "errors")])
def test_a_no_plan_answer_is_counted_and_logged_as_information(error: str, level: int, counted: str,
                                                               caplog: pytest.LogCaptureFixture) -> None:
    slots = EnvSlots(["MiniGrid-UnlockPickup-v0"] * 2, method="lgrl", planner=_Refusing(error))
    with caplog.at_level(logging.DEBUG, logger="lgrl_trainer.rl.vec_env"):
        slots.reset_all()
    said = [r for r in caplog.records if "planner error for env slot" in r.getMessage()]
    assert len(said) == 2 and {r.levelno for r in said} == {level}
    assert getattr(slots.planner_stats, counted) == 2
    slots.close()


def test_the_in_process_planners_no_plan_is_the_services() -> None:
    # UnlockPickup with its box gone: the rule planner has no plan. In-process, that must be the
    # same answer the service gives (NO_PLAN_ERROR, 502), or EnvSlots counts it as a failure.
    import gymnasium as gym
    import minigrid  # noqa: F401  (registers the envs)

    from lgrl_trainer.grounding.world import world_state
    from lgrl_trainer.planning.local_planner import LocalPlanner

    env = gym.make("MiniGrid-UnlockPickup-v0")
    env.reset(seed=0)
    world = world_state(env, observability="full")
    world = world.model_copy(update={"objects": [o for o in world.objects if o.type != "box"]})
    [answer] = LocalPlanner().plan_batch([PlanRequest(run_id="r", episode_id="e", world=world)])
    assert isinstance(answer, PlanError) and answer.error == NO_PLAN_ERROR and answer.status == 502
