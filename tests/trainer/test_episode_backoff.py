"""The scripted executor stuck on a subgoal while the planner has no usable answer: the episode
asks again on the plan_failed schedule (4, 8, 16, ... steps), not at every step it stays stuck.
(A local model with fallback off, whose answers the planner refused, was asked 421 times in one
DoorKey-8x8 episode of 640 steps before this.)"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import minigrid  # noqa: F401  (registers the envs)

from lgrl_shared.grammar import make_subgoal
from lgrl_shared.schemas import PlanError, PlanRequest, PlanResponse
from lgrl_trainer.grounding.executor import ScriptedExecutor
from lgrl_trainer.grounding.tracker import SubgoalTracker
from lgrl_trainer.runs.episodes import run_episode

GOAL = make_subgoal("go_to", "goal")


class _FirstThenRefusing:
    """Answers the first request with "go to the goal" (behind DoorKey's locked door, so the
    executor without the key is stuck on it), then refuses every request, as the planner does
    with a model answer it cannot use and no fallback."""

    def __init__(self) -> None:
        self.requests: list[int] = []

    def plan_batch(self, requests: Sequence[PlanRequest]) -> list[PlanResponse | PlanError]:
        out: list[PlanResponse | PlanError] = []
        for r in requests:
            self.requests.append(r.world.step)
            if len(self.requests) == 1:
                out.append(PlanResponse(subgoal=GOAL, plan=[GOAL], backend="rule", trace_id="t1", latency_ms=0.0))
            else:
                out.append(PlanError(error="invalid_llm_output", detail="the model named no action", status=502))
        return out


def test_a_stuck_executor_waits_for_the_planners_retry() -> None:
    env = gym.make("MiniGrid-DoorKey-8x8-v0")
    planner = _FirstThenRefusing()
    tracker = SubgoalTracker(reward_mode="lgrl", observability="full", env_id="MiniGrid-DoorKey-8x8-v0")
    result = run_episode(env, 0, ScriptedExecutor("full"), tracker, planner)
    assert not result.success and result.steps == env.unwrapped.max_steps
    steps = planner.requests
    # the first answer, the stuck boundary right after it, then the backoff: waits of 4, 8, ... 256
    assert steps[:2] == [0, 0]
    waits = [b - a for a, b in zip(steps[1:], steps[2:])]
    assert waits == [min(4 * 2 ** i, 256) for i in range(len(waits))], steps
    assert len(steps) <= 10
