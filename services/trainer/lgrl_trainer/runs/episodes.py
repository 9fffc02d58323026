"""One evaluation episode: the env, an Agent, the subgoal tracker and a Planner, in lockstep.

The planner is asked only at subgoal boundaries (episode start, and the step that completes a
subgoal), exactly as in training. Any agent that maps (env, obs, subgoal, plan) to an action
fits the `Agent` protocol: the scripted shortest-path executor (which measures the planner
alone) and, later, a trained policy.

The end of a go_to mission needs one more action after its last subgoal holds: MiniGrid's
GoToDoor/GoToObject succeed only on `done` next to the target. The planner then repeats that
last subgoal, the tracker holds it (see lgrl_trainer.grounding.tracker), and the executor answers `done`.

A planner answer that already holds and is given twice in a row at one boundary ("open the
purple door" while the agent faces another purple door it just walked through) is acted on
without a completion check, and the planner is asked again after the step.

A subgoal the agent reports it cannot do (`agent.stuck`, e.g. a search with nothing left to
explore) is a boundary as well: the planner is asked again, at most once per step, and not while
it is backing off after an error (`SubgoalTracker.plan_failed`: 4, 8, 16, ... steps).

`episode_steps` is the episode with the planner left out: it yields each PlanRequest too and is
sent the answer, so a caller can keep many episodes going while a slow planner answers
(lgrl_trainer.tools.evaluate's lanes); `episode_loop` answers those requests itself, one at a time.
Either way an episode acts only once it has its answer, so its result does not depend on when
the answer came.
"""

from __future__ import annotations

import itertools
import uuid
from collections.abc import Generator, Sequence
from dataclasses import dataclass, field
from typing import Protocol

from lgrl_shared.schemas import PlanError, PlanRequest, PlanResponse, Subgoal
from lgrl_trainer.grounding.tracker import SubgoalTracker
from lgrl_trainer.planning.interface import Planner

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


ActionRequest = tuple[dict, "Subgoal | None", list[Subgoal]]
"""What an episode asks its agent for an action with: (obs, subgoal, remaining plan)."""

Answer = PlanResponse | PlanError


def episode_loop(
    env,
    seed: int,
    agent: Agent,
    tracker: SubgoalTracker,
    planner: Planner,
    run_id: str = "eval",
    backend: str | None = None,
) -> Generator[ActionRequest, int, EpisodeResult]:
    """One episode as a generator: it yields each (obs, subgoal, plan) the agent must act on and
    is sent the action; it returns the EpisodeResult. `agent` gives `reset` and `stuck`; who picks
    the action is up to the caller, so many episodes can share one batched policy forward. The
    planner is asked here, and waited for, at every boundary."""
    steps = episode_steps(env, seed, agent, tracker, run_id, backend)
    try:
        item = next(steps)
        while True:
            if isinstance(item, PlanRequest):
                item = steps.send(planner.plan_batch([item])[0])
            else:
                item = steps.send((yield item))
    except StopIteration as end:
        return end.value


def episode_steps(
    env,
    seed: int,
    agent: Agent,
    tracker: SubgoalTracker,
    run_id: str = "eval",
    backend: str | None = None,
) -> Generator[ActionRequest | PlanRequest, int | Answer, EpisodeResult]:
    """`episode_loop` without a planner: it also yields each PlanRequest and is sent its answer."""
    obs, _ = env.reset(seed=seed)
    tracker.reset(env, obs)
    agent.reset(env, obs)
    asker = _Asker(tracker, run_id, f"seed-{seed}", backend)
    current: Subgoal | None = None
    plan: list[Subgoal] = []
    asked_again = False  # this step's subgoal failed and the planner was asked again
    while True:
        if tracker.needs_plan:
            current, plan = yield from asker.ask(env)
        action = yield obs, current, plan
        stuck = getattr(agent, "stuck", False) and current is not None and not asked_again and not tracker.held
        if stuck and not tracker.backing_off:
            # The agent sees no way to do this subgoal (a search with nothing left to explore,
            # a target walled off): the subgoal has failed, which is a boundary too. Not while
            # the planner's last answer was an error: it waits its turn (plan_failed), or a
            # planner that cannot answer would be asked at every step the agent stays stuck.
            tracker.needs_plan = True
            asked_again = True
            continue
        asked_again = False
        obs, reward, terminated, truncated, _ = env.step(action)
        st = tracker.step(env, obs, reward, terminated, truncated)
        if terminated or truncated:
            break
        if st.completed is not None:
            plan = plan[1:]
    return EpisodeResult(
        seed=seed,
        success=st.success,
        steps=int(st.episode_steps),
        planner_calls=asker.calls,
        subgoals_done=st.subgoals_done,
        planner_errors=asker.errors,
    )


def run_episode(
    env,
    seed: int,
    agent: Agent,
    tracker: SubgoalTracker,
    planner: Planner,
    run_id: str = "eval",
    backend: str | None = None,
) -> EpisodeResult:
    """One episode, `agent.act` choosing every action."""
    loop = episode_loop(env, seed, agent, tracker, planner, run_id, backend)
    try:
        obs, subgoal, plan = next(loop)
        while True:
            obs, subgoal, plan = loop.send(agent.act(env, obs, subgoal, plan))
    except StopIteration as end:
        return end.value


# Request ids must be unique within a run_id: one eval process runs the same seeds on several
# envs, and two evals of one checkpoint share the run_id, so ids are this process's token and a
# counter. A retry resends the same request, hence the same id.
_PROCESS_TOKEN = uuid.uuid4().hex[:12]
_REQUESTS = itertools.count(1)


@dataclass
class _Asker:
    """Asks the planner at one boundary until an answer is taken up by the tracker."""

    tracker: SubgoalTracker
    run_id: str
    episode_id: str
    backend: str | None
    calls: int = 0
    errors: list[str] = field(default_factory=list)

    def ask(self, env) -> Generator[PlanRequest, Answer, tuple[Subgoal | None, list[Subgoal]]]:
        """Yields each request and is sent its answer; returns the subgoal and plan taken up."""
        previous: Subgoal | None = None
        for _ in range(MAX_ASKS_PER_BOUNDARY):
            request = PlanRequest(
                run_id=self.run_id,
                episode_id=self.episode_id,
                world=self.tracker.world_state(env),
                history=self.tracker.history,
                backend=self.backend,
                request_id=f"{_PROCESS_TOKEN}-{next(_REQUESTS)}",
            )
            answer = yield request
            self.calls += 1
            if isinstance(answer, PlanError):
                self.errors.append(f"{answer.error}: {answer.detail}")
                self.tracker.plan_failed()  # keep what we have; ask again a few steps later
                return self.tracker.subgoal, []
            if not self.tracker.set_plan(answer.subgoal, answer.plan):
                return answer.subgoal, list(answer.plan)
            if answer.subgoal == previous or not self.tracker.needs_plan:
                return answer.subgoal, list(answer.plan)
            previous = answer.subgoal
        return previous, []
