"""EnvSlots' subgoal boundaries off the critical path: the envs keep stepping while the planner answers.

The synchronous path (EnvSlots without `async_planning`) asks the planner at the end of every
vector step for all envs at a boundary and waits for the answer. With a far or slow planner
that wait is the collector's speed. `SlotPlanner` instead sends each vector step's boundaries
as one batch on a PlanPipe (at most `max_in_flight` batches out at once) and handles answers by
these rules:

1. On time. When the planner's recent round trips fit in the wait budget (`wait_ms`; a planner
   on loopback), a vector step waits for its own answers up to that budget, in the same rounds
   as the synchronous path. Answers in time are installed before the next action, exactly as
   the synchronous path installs them, so a run on loopback means what it always meant.
   When round trips do not fit in the budget, a step does not wait at all: waiting part of the
   budget for an answer that comes after it would slow every step and buy nothing.
2. Late, mid-episode. The env goes on with the next subgoal of the plan the planner gave it last
   (PlanResponse.plan is the whole remaining plan): a provisional subgoal, tracked, completed and
   paid by the tracker's unchanged rules. Why this and not "keep the previous subgoal" or a
   no-op: the previous subgoal is already complete (no completion to check, no reward to pay)
   and Minigrid has no true no-op (`done` ends GoToDoor episodes); the planner's own next step
   is what it would answer in nearly every case, and the tracker checks it against the real env.
   With no plan left (none was given), the env keeps the text it shows and no subgoal is
   checked until the answer comes.
   When the answer comes and the provisional subgoal is still in progress, the answer replaces
   it (SubgoalTracker.revise_plan): the same subgoal with the planner's current plan, or the
   planner's other choice. Once the provisional subgoal is completed the boundary the answer
   was for has passed: the answer is dropped, and the new boundary is asked.
3. Late, episode start. An episode has no plan before its first answer. With a slow planner
   each slot keeps a standby env beside its active one: reset with a seed of its own and
   planned while the active env runs, it takes over when the active episode ends, its first
   subgoal already installed against its (untouched) first state; the old env then resets and
   becomes the slot's standby. A slot whose standby is not ready yet resets in place and goes on
   by rule 2 (no plan: no subgoal until the answer).
4. Stale answers. Each request is addressed to (slot, episode, boundary) and its request id;
   an answer for an episode that has ended, for a boundary already passed, or superseded by a
   newer request of the same env is dropped (counted in `dropped`).
5. Bounded lag. A request in flight longer than `max_lag_s` (a planner down or stalled) stops the
   collector until the answers come, so an outage pauses training as it always did (HttpPlanner
   retries, and past its deadline raises PlannerUnavailable: checkpoint and exit code 3) instead
   of filling rollouts with envs that have no subgoal.

Rewards stay exact: the tracker alone decides completion and pays, once per subgoal per
episode; a late answer is installed against the world as it is when it arrives.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from lgrl_shared.schemas import NO_PLAN_ERROR, PlanError, PlanRequest, PlanResponse

from lgrl_trainer.grounding.tracker import SubgoalTracker
from lgrl_trainer.planning.async_planning import Finished, PlanPipe

if TYPE_CHECKING:
    from lgrl_trainer.rl.vec_env import EnvSlots

log = logging.getLogger(__name__)

ACTIVE, STANDBY = "active", "standby"

# Rounds of planning per vector step: a round re-asks for envs whose new subgoal already held.
MAX_PLAN_ROUNDS = 4


@dataclass(frozen=True)
class AsyncPlanning:
    """How a collector plans against a planner service (picklable: part of the collector's spec)."""

    wait_ms: float = 50.0
    """how long a vector step waits for its answers while the planner's round trips fit in it."""
    max_in_flight: int = 8
    """planner batches (one per vector step at most) in flight at once, per collector."""
    max_lag_s: float = 10.0
    """a request unanswered this long stops the collector until the answers come."""
    standby: bool = True
    """with a slow planner, keep a planned standby episode per slot for episode starts."""

    def __post_init__(self) -> None:
        if self.wait_ms < 0 or self.max_lag_s <= 0 or self.max_in_flight < 1:
            raise ValueError(f"planner wait must be >= 0 ms, max lag > 0 s and max in flight >= 1; got {self}")

    @property
    def wait_s(self) -> float:
        return self.wait_ms / 1000.0


@dataclass(frozen=True)
class _Ask:
    """Where one request's answer goes."""

    lane: str  # ACTIVE or STANDBY
    slot: int
    episode_no: int
    boundary: int  # the tracker's subgoals_done when it was asked
    request_id: str


@dataclass
class _Standby:
    env: object
    tracker: SubgoalTracker
    obs: dict
    episode_no: int


class SlotPlanner:
    """The rules of the module docstring for one EnvSlots; it owns the PlanPipe."""

    def __init__(self, slots: EnvSlots, pipe: PlanPipe, cfg: AsyncPlanning) -> None:
        self.slots = slots
        self.pipe = pipe
        self.cfg = cfg
        n = len(slots.envs)
        # (lane, slot) -> the latest request of that env: (request id, episode_no, boundary)
        self._awaiting: dict[tuple[str, int], tuple[str, int, int]] = {}
        self._provisional: dict[int, tuple[int, int]] = {}  # slot -> (episode_no, boundary) gone on provisionally
        self._late_counted: set[str] = set()  # requests out that were counted late (until answered)
        self._standby: list[_Standby | None] = [None] * n
        self._standby_rng = np.random.default_rng([slots.seed, 17])  # apart from the active envs' seeds
        self._step = 0
        self._slow = False
        self._lag_warned = False

    # -- the boundary step ----------------------------------------------------------------------

    def plan(self, wait_all: bool = False) -> None:
        """After a vector step (or the first resets, `wait_all`): send, wait by rule 1, install."""
        stats = self.slots.planner_stats
        stats.vector_steps += 1
        self._step += 1
        self._slow = self.pipe.rtt_mean_s > self.cfg.wait_s or self.pipe.oldest_age_s() > self.cfg.wait_s
        budget = math.inf if wait_all else (0.0 if self._slow else self.cfg.wait_s)
        deadline = time.monotonic() + budget
        changed: set[int] = set()
        unsent: set[int] = set()
        for _ in range(MAX_PLAN_ROUNDS):
            unsent = self._send()
            finished = self.pipe.collect(until=deadline, all_of=lambda tag: tag[0] == self._step)
            again = self._take(finished, changed)
            if not again or time.monotonic() >= deadline:
                break
        self._go_on_provisionally(unsent, changed)
        if self.pipe.oldest_age_s() > self.cfg.max_lag_s:
            self._wait_out_lag(changed)
        for i in changed:
            self.slots._set_text(i)

    def _send(self) -> set[int]:
        """One batch with every env at an open boundary not asked yet; the active slots that could
        not be sent (max_in_flight batches out) come back."""
        s = self.slots
        asks: list[tuple[str, int, SubgoalTracker, object, int]] = []
        for i, tr in enumerate(s.trackers):
            if tr.needs_plan and not self._asked(ACTIVE, i, s._episode_no[i], tr):
                asks.append((ACTIVE, i, tr, s.envs[i], s._episode_no[i]))
        for i, sb in enumerate(self._standby):
            if sb is not None and sb.tracker.needs_plan and not self._asked(STANDBY, i, sb.episode_no, sb.tracker):
                asks.append((STANDBY, i, sb.tracker, sb.env, sb.episode_no))
        if not asks:
            return set()
        if not self.pipe.can_send():
            return {i for lane, i, *_ in asks if lane == ACTIVE}
        requests, addresses = [], []
        for lane, i, tr, env, no in asks:
            rid = s._next_request_id()
            requests.append(PlanRequest(run_id=s.run_id, episode_id=f"s{i}-e{no}", world=tr.world_state(env),
                                        history=tr.history, request_id=rid))
            addresses.append(_Ask(lane, i, no, tr.subgoals_done, rid))
            self._awaiting[(lane, i)] = (rid, no, tr.subgoals_done)
        self.pipe.send(requests, tag=(self._step, addresses))
        s.planner_stats.calls += 1
        s.planner_stats.requests += len(requests)
        return set()

    def _asked(self, lane: str, i: int, episode_no: int, tracker: SubgoalTracker) -> bool:
        """A request for this env's current boundary is out (an older one does not count)."""
        out = self._awaiting.get((lane, i))
        return out is not None and out[1:] == (episode_no, tracker.subgoals_done)

    def _take(self, finished: list[Finished], changed: set[int]) -> bool:
        """Install the answers that still apply; True when a new subgoal already held (ask again)."""
        again = False
        for batch in finished:
            self.slots.planner_stats.latency_s += batch.rtt_s
            self.slots.planner_stats.answered += 1
            for ask, resp in zip(batch.tag[1], batch.results):
                again |= self._answer(ask, resp, changed)
        return again

    def _answer(self, ask: _Ask, resp: PlanResponse | PlanError, changed: set[int]) -> bool:
        s = self.slots
        self._late_counted.discard(ask.request_id)
        tracker = self._tracker_for(ask)
        key = (ask.lane, ask.slot)
        latest = self._awaiting.get(key)
        if latest is not None and latest[0] == ask.request_id:
            del self._awaiting[key]
        if tracker is None or latest is None or latest[0] != ask.request_id or tracker.subgoals_done != ask.boundary:
            s.planner_stats.dropped += 1  # rule 4: the episode ended, the boundary passed, or asked again
            self._count_error(resp)  # still a decision the planner made: the counts match its own
            return False
        if ask.lane == ACTIVE and self._provisional.get(ask.slot) == (ask.episode_no, ask.boundary):
            del self._provisional[ask.slot]
            changed.add(ask.slot)
            return self._revise(ask.slot, tracker, resp)
        again, installed = s._install(ask.slot, tracker, resp)
        if installed and ask.lane == ACTIVE:
            changed.add(ask.slot)
        return again

    def _revise(self, i: int, tracker: SubgoalTracker, resp: PlanResponse | PlanError) -> bool:
        """Rule 2's late answer, a provisional subgoal still in progress."""
        stats = self.slots.planner_stats
        if isinstance(resp, PlanError):  # nothing better than the plan it goes on with
            self._count_error(resp)
            return False
        try:
            return tracker.revise_plan(resp.subgoal, resp.plan)
        except ValueError as exc:
            stats.errors += 1
            log.warning("unusable plan for env slot %d: %s", i, exc)
            return False

    def _count_error(self, resp: PlanResponse | PlanError) -> None:
        """A PlanError not installed (dropped, or late for a provisional subgoal): counted as the
        synchronous path counts it, so planner/errors and planner/no_plan match the planner's."""
        if isinstance(resp, PlanError):
            if resp.error == NO_PLAN_ERROR:
                self.slots.planner_stats.no_plan += 1
            else:
                self.slots.planner_stats.errors += 1

    def _tracker_for(self, ask: _Ask) -> SubgoalTracker | None:
        s = self.slots
        if ask.lane == ACTIVE:
            return s.trackers[ask.slot] if s._episode_no[ask.slot] == ask.episode_no else None
        sb = self._standby[ask.slot]
        return sb.tracker if sb is not None and sb.episode_no == ask.episode_no else None

    # -- late envs --------------------------------------------------------------------------------

    def _go_on_provisionally(self, unsent: set[int], changed: set[int]) -> None:
        """Rule 2 for every active env whose answer did not come in time."""
        s = self.slots
        for i, tr in enumerate(s.trackers):
            out = self._awaiting.get((ACTIVE, i))
            rid = out[0] if out is not None and self._asked(ACTIVE, i, s._episode_no[i], tr) else None
            if not tr.needs_plan or (rid is None and i not in unsent):
                continue  # answered, or left for the next step as the synchronous path leaves it
            if rid is not None and rid not in self._late_counted:
                self._late_counted.add(rid)
                s.planner_stats.late += 1
            for _ in range(MAX_PLAN_ROUNDS):
                rest = tr.plan
                if not tr.needs_plan or not rest:
                    break
                boundary = tr.subgoals_done
                try:
                    again = tr.set_plan(rest[0], rest)
                except ValueError:
                    break
                s.planner_stats.provisional += 1
                changed.add(i)
                if not again:
                    self._provisional[i] = (s._episode_no[i], boundary)
                    break
                # It already held: completed unpaid (the tracker's rule); the request out is for a
                # boundary that has passed (its answer will be dropped); the next step asks anew.

    def _wait_out_lag(self, changed: set[int]) -> None:
        """Rule 5: the planner is down or stalled; wait as the synchronous path did."""
        if not self._lag_warned:
            log.warning("planner answers are %.0f s late (over %.0f s): the collector waits for them",
                        self.pipe.oldest_age_s(), self.cfg.max_lag_s)
            self._lag_warned = True
        while self.pipe.oldest_age_s() > self.cfg.max_lag_s:
            self._take(self.pipe.collect(until=time.monotonic() + 0.5), changed)
        log.info("planner answers are coming again; the collector goes on")
        self._lag_warned = False

    # -- standby episodes (rule 3) -----------------------------------------------------------------

    def episode_ended(self, i: int) -> bool:
        """Slot i's episode ended. True when a ready standby took over (EnvSlots then starts its
        episode without a reset); False: EnvSlots resets the env in place, as always."""
        self._awaiting.pop((ACTIVE, i), None)  # its answer, if it comes, is dropped (rule 4)
        self._provisional.pop(i, None)
        if not (self._slow and self.cfg.standby):
            return False
        sb = self._standby[i]
        if sb is None:
            self._standby[i] = self._new_standby(i)
            return False
        if sb.tracker.needs_plan or (STANDBY, i) in self._awaiting:
            return False
        s = self.slots
        s.envs[i], sb.env = sb.env, s.envs[i]
        s.trackers[i], sb.tracker = sb.tracker, s.trackers[i]
        obs, episode_no = sb.obs, sb.episode_no
        sb.obs, _ = sb.env.reset()
        sb.tracker.reset(sb.env, sb.obs)
        sb.episode_no = s._new_episode_no(i)
        self._awaiting.pop((STANDBY, i), None)
        s._begin_episode(i, obs, episode_no)
        s.planner_stats.standby += 1
        return True

    def _new_standby(self, i: int) -> _Standby:
        from lgrl_trainer.rl.vec_env import make_env  # vec_env imports this module

        s = self.slots
        env = make_env(s.env_ids[i])
        obs, _ = env.reset(seed=int(self._standby_rng.integers(2**31)))
        tracker = s._new_tracker(i)
        tracker.reset(env, obs)
        return _Standby(env, tracker, obs, s._new_episode_no(i))

    def close(self) -> None:
        self.pipe.close()
        for sb in self._standby:
            if sb is not None:
                sb.env.close()
