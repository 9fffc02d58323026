"""One evaluation episode: the env, an Agent, the subgoal tracker and a Planner, in lockstep.

The planner is asked only at subgoal boundaries (episode start, and the step that completes a
subgoal), exactly as in training. Any agent that maps (env, obs, subgoal, plan) to an action
fits the `Agent` protocol: the scripted shortest-path executor (which measures the planner
alone) and, later, a trained policy.

The end of a go_to mission needs one more action after its last subgoal holds: MiniGrid's
GoToDoor/GoToObject succeed only on `done` next to the target. So when the subgoal just
completed was the last of the plan and the episode goes on, the agent acts once more on that
subgoal (the executor answers `done`) before the planner is asked again.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

from lgrl_shared.schemas import PlanError, PlanRequest, Subgoal
from lgrl_trainer.planning import Planner
from lgrl_trainer.tracker import SubgoalTracker

MAX_ASKS_PER_BOUNDARY = 8  # answers that are already complete before one is taken up


class Agent(Protocol):
    def reset(self, env, obs) -> None:
        """A new episode begins with `obs`."""
        ...

    def act(self, env, obs, subgoal: Subgoal | None, plan: Sequence[Subgoal]) -> int:
        """The action for this step; `plan` is the remaining plan, first = subgoal."""
        ...


@dataclass
class EpisodeResult:
    seed: int
    success: bool
    steps: int
    planner_calls: int
    subgoals_done: int
    planner_errors: list[str] = field(default_factory=list)


def run_episode(
    env,
    seed: int,
    agent: Agent,
    tracker: SubgoalTracker,
    planner: Planner,
    run_id: str = "eval",
    backend: str | None = None,
) -> EpisodeResult:
    obs, _ = env.reset(seed=seed)
    tracker.reset(env, obs)
    agent.reset(env, obs)
    episode_id = f"seed-{seed}"
    calls = 0
    errors: list[str] = []
    current: Subgoal | None = None
    plan: list[Subgoal] = []
    finishing = False  # the last subgoal of the plan holds; act on it once more before asking
    success = False
    while True:
        if tracker.needs_plan and not finishing:
            current, plan = None, []
            for _ in range(MAX_ASKS_PER_BOUNDARY):
                request = PlanRequest(
                    run_id=run_id,
                    episode_id=episode_id,
                    world=tracker.world_state(env),
                    history=tracker.history,
                    backend=backend,
                )
                answer = planner.plan_batch([request])[0]
                calls += 1
                if isinstance(answer, PlanError):
                    errors.append(f"{answer.error}: {answer.detail}")
                    break
                if not tracker.set_plan(answer.subgoal, answer.plan):
                    current, plan = answer.subgoal, list(answer.plan)
                    break
                if len(answer.plan) == 1:
                    current, plan, finishing = answer.subgoal, list(answer.plan), True
                    break
                if not tracker.needs_plan:
                    break
        action = agent.act(env, obs, current, plan)
        finishing = False
        obs, reward, terminated, truncated, _ = env.step(action)
        st = tracker.step(env, obs, reward, terminated, truncated)
        if terminated or truncated:
            success = st.success
            break
        if st.completed is not None:
            plan = plan[1:]
            finishing = not plan
    return EpisodeResult(
        seed=seed,
        success=success,
        steps=int(st.episode_steps),
        planner_calls=calls,
        subgoals_done=st.subgoals_done,
        planner_errors=errors,
    )
