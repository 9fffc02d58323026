"""Many Minigrid envs stepped in one process, with their subgoal trackers and the planner.

On two cores one process per env loses to one flat loop: Minigrid's step is pure Python, so
the only win is to spend nothing around it. This module keeps per-env state in numpy arrays
(images, token rows, returns), steps the unwrapped envs directly, resets them in place
(autoreset without leaking: the final observation of an episode is kept apart for the
truncation bootstrap), tokenises text only when it changes (episode start, subgoal
boundary), and asks the planner once per vector step for all envs at a subgoal boundary:
synchronously (wait for the answer), or, with `async_planning` and a planner factory, off the
critical path by the rules of lgrl_trainer.rl.slot_planning.
"""

from __future__ import annotations

import logging
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field

import gymnasium as gym
import minigrid  # noqa: F401  (registers the MiniGrid-* ids)
import numpy as np
from lgrl_shared.schemas import NO_PLAN_ERROR, PlanError, PlanRequest, PlanResponse

from lgrl_trainer.grounding.observation import install_fast_obs
from lgrl_trainer.grounding.rewards import RewardConfig, reward_mode_for
from lgrl_trainer.grounding.tracker import SubgoalTracker
from lgrl_trainer.planning.interface import Planner
from lgrl_trainer.rl.config import policy_sees_subgoal, uses_subgoals
from lgrl_trainer.rl.slot_planning import MAX_PLAN_ROUNDS, AsyncPlanning, SlotPlanner
from lgrl_trainer.rl.text_layout import TextLayout

log = logging.getLogger(__name__)



def make_env(env_id: str):
    """The unwrapped Minigrid env the trainer steps, with the fast, bit-identical observation."""
    env = gym.make(env_id).unwrapped
    install_fast_obs(env)
    return env


def vocab_size() -> int:
    from lgrl_shared.vocab import VOCAB

    return len(VOCAB)


@dataclass
class Episode:
    """One finished episode, for logging and the curriculum."""

    env_id: str
    ret: float
    length: int
    success: bool
    subgoals: int
    started: int = 0
    """the vector step of its slots (EnvSlots.steps) at which it began (lgrl_trainer.runs.settled)."""


def is_no_plan(error: PlanError) -> bool:
    """The planner found no plan for the world (it allows none, e.g. the box is gone): an
    answer, not a failed decision."""
    return error.error == NO_PLAN_ERROR


@dataclass
class PlannerStats:
    calls: int = 0
    """plan_batch calls."""
    requests: int = 0
    """PlanRequests in them."""
    errors: int = 0
    """failed decisions: PlanError items other than no_plan, and unusable plans."""
    no_plan: int = 0
    """PlanError items in which the rule planner says it has no plan for the world (e.g. the
    agent destroyed the box): a legitimate answer, not a failed decision."""
    latency_s: float = 0.0
    """round trips of the answered calls, summed."""
    answered: int = 0
    """plan_batch calls whose answers came back (asynchronous: not always those sent in the same rollout)."""
    vector_steps: int = 0
    late: int = 0
    """boundaries whose answer missed its vector step's wait (asynchronous planning only)."""
    provisional: int = 0
    """subgoals taken from the remaining plan while an answer was late."""
    dropped: int = 0
    """answers that came for an ended episode or a boundary already passed."""
    standby: int = 0
    """episodes begun from a standby env whose first subgoal was planned ahead."""

    def add(self, other: PlannerStats) -> None:
        self.calls += other.calls
        self.requests += other.requests
        self.errors += other.errors
        self.no_plan += other.no_plan
        self.latency_s += other.latency_s
        self.answered += other.answered
        self.vector_steps += other.vector_steps
        self.late += other.late
        self.provisional += other.provisional
        self.dropped += other.dropped
        self.standby += other.standby


@dataclass
class StepResult:
    reward: np.ndarray  # (N,) float32
    done: np.ndarray  # (N,) bool: the episode ended at this step
    truncated: np.ndarray  # indices of envs whose episode was cut by the time limit
    final_image: np.ndarray  # (len(truncated), 7, 7, 3): their last observation
    final_text: np.ndarray  # (len(truncated), L)


@dataclass
class EnvSlots:
    """N envs (one env id per slot), their trackers, and the observation arrays the policy reads."""

    env_ids: list[str]
    method: str
    observability: str = "full"
    seed: int = 1
    text_layout: TextLayout = field(default_factory=TextLayout)
    planner: Planner | None = None
    run_id: str = "run"
    episodes: list[Episode] = field(default_factory=list)
    planner_stats: PlannerStats = field(default_factory=PlannerStats)
    async_planning: AsyncPlanning | None = None
    """plan off the critical path (lgrl_trainer.rl.slot_planning); needs `planner_factory`."""
    planner_factory: Callable[[], Planner] | None = None
    """builds one planner per PlanPipe worker thread (asynchronous planning)."""
    reward_cfg: RewardConfig = field(default_factory=RewardConfig)
    """the LGRL reward's weights and distance shaping (methods lgrl, no-guidance)."""

    def __post_init__(self) -> None:
        asynchronous = self.async_planning is not None and self.planner_factory is not None
        if uses_subgoals(self.method) and self.planner is None and not asynchronous:
            raise ValueError(f"method {self.method!r} needs a planner")
        n = len(self.env_ids)
        self.envs = [make_env(env_id) for env_id in self.env_ids]
        self.trackers: list[SubgoalTracker] | None = None
        if uses_subgoals(self.method):
            self.trackers = [self._new_tracker(i) for i in range(n)]
        self._show_subgoal = policy_sees_subgoal(self.method)
        self.image = np.zeros((n, 7, 7, 3), dtype=np.uint8)
        self.text = np.zeros((n, self.text_layout.tokens), dtype=np.int64)
        self._texts: list[tuple[str, str] | None] = [None] * n
        # Every distinct (mission, subgoal) gets an id, in order of first use; rows[id] is its token row.
        self._text_ids: dict[tuple[str, str], int] = {}
        self.token_rows: list[np.ndarray] = []
        self.text_id = np.zeros(n, dtype=np.int64)
        self._ret = np.zeros(n, dtype=np.float64)
        self._len = np.zeros(n, dtype=np.int64)
        self._episode_no = [0] * n  # the active episode's number in its slot
        self.steps = 0  # vector steps begun by these slots
        self._started = [0] * n  # the vector step (0-based) of each slot's active episode's first action
        self._episodes_begun = [0] * n  # episode numbers given out in the slot (standby ones too)
        # Idempotency keys of plan requests: unique within the run across resumes (the prefix is
        # this process's), equal on a retry of the same batch (HttpPlanner resends the same body).
        self._request_prefix = uuid.uuid4().hex[:12]
        self._requests_made = 0
        self._rng = np.random.default_rng(self.seed)
        self._async: SlotPlanner | None = None
        if asynchronous and self.trackers is not None:
            from lgrl_trainer.planning.async_planning import PlanPipe

            pipe = PlanPipe(self.planner_factory, self.async_planning.max_in_flight)
            self._async = SlotPlanner(self, pipe, self.async_planning)

    def _new_tracker(self, i: int) -> SubgoalTracker:
        return SubgoalTracker(reward_mode=reward_mode_for(self.method), observability=self.observability,
                              reward_cfg=self.reward_cfg, env_id=self.env_ids[i])

    def _new_episode_no(self, i: int) -> int:
        self._episodes_begun[i] += 1
        return self._episodes_begun[i]

    # -- episodes ---------------------------------------------------------------------------

    def reset_all(self) -> None:
        for i, env in enumerate(self.envs):
            obs, _ = env.reset(seed=int(self._rng.integers(2**31)))
            self._start_episode(i, obs)
        if self._async is not None:
            self._async.plan(wait_all=True)  # every first subgoal before the first action
        else:
            self._plan_boundaries()

    def _start_episode(self, i: int, obs: dict) -> None:
        """Slot i's env was just reset in place: a new episode, its tracker reset."""
        if self.trackers is not None:
            self.trackers[i].reset(self.envs[i], obs)
        self._begin_episode(i, obs, self._new_episode_no(i))

    def _begin_episode(self, i: int, obs: dict, episode_no: int) -> None:
        """Slot i's observation arrays for the episode its env and tracker have just begun."""
        self.image[i] = obs["image"]
        self._ret[i] = 0.0
        self._len[i] = 0
        self._episode_no[i] = episode_no
        self._started[i] = self.steps
        self._set_text(i)

    def _set_text(self, i: int) -> None:
        sub = self.trackers[i].subgoal_text if (self.trackers is not None and self._show_subgoal) else ""
        text = (self.envs[i].mission, sub)
        if text != self._texts[i]:
            tid = self._text_ids.get(text)
            if tid is None:
                tid = self._text_ids[text] = len(self.token_rows)
                self.token_rows.append(self.text_layout.encode(*text))
            self.text[i] = self.token_rows[tid]
            self.text_id[i] = tid
            self._texts[i] = text

    # -- one vector step ----------------------------------------------------------------------

    def step(self, actions: np.ndarray) -> StepResult:
        n = len(self.envs)
        reward = np.zeros(n, dtype=np.float32)
        done = np.zeros(n, dtype=bool)
        truncated: list[int] = []
        finals: list[np.ndarray] = []
        final_texts: list[np.ndarray] = []
        trackers = self.trackers
        self.steps += 1  # an episode begun in this step acts first in the next one
        for i, env in enumerate(self.envs):
            obs, r, term, trunc, _ = env.step(int(actions[i]))
            if trackers is not None:
                st = trackers[i].step(env, obs, r, term, trunc)
                r_i, success, subgoals = st.reward, st.success, st.subgoals_done
            else:
                r_i, success, subgoals = float(r), bool(term) and r > 0, 0
            reward[i] = r_i
            self._ret[i] += r_i
            self._len[i] += 1
            if term or trunc:
                done[i] = True
                self.episodes.append(Episode(self.env_ids[i], float(self._ret[i]), int(self._len[i]), success, subgoals, self._started[i]))
                if trunc and not term:
                    truncated.append(i)
                    finals.append(obs["image"])
                    final_texts.append(self.text[i].copy())
                if self._async is None or not self._async.episode_ended(i):
                    obs, _ = env.reset()
                    self._start_episode(i, obs)
            else:
                self.image[i] = obs["image"]
        if self._async is not None:
            self._async.plan()
        elif trackers is not None:
            self._plan_boundaries()
        idx = np.asarray(truncated, dtype=np.int64)
        final_image = np.stack(finals) if finals else np.zeros((0, 7, 7, 3), dtype=np.uint8)
        final_text = np.stack(final_texts) if final_texts else np.zeros((0, self.text_layout.tokens), dtype=np.int64)
        return StepResult(reward, done, idx, final_image, final_text)

    # -- planning -------------------------------------------------------------------------------

    def _next_request_id(self) -> str:
        self._requests_made += 1
        return f"{self._request_prefix}-{self._requests_made}"

    def _plan_boundaries(self) -> None:
        """Ask the planner, in one batch, for every env at a subgoal boundary; update token rows."""
        trackers = self.trackers
        if trackers is None:
            return
        self.planner_stats.vector_steps += 1
        changed: set[int] = set()
        for _ in range(MAX_PLAN_ROUNDS):
            need = [i for i, tr in enumerate(trackers) if tr.needs_plan]
            if not need:
                break
            requests = [
                PlanRequest(
                    run_id=self.run_id,
                    episode_id=f"s{i}-e{self._episode_no[i]}",
                    world=trackers[i].world_state(self.envs[i]),
                    history=trackers[i].history,
                    request_id=self._next_request_id(),
                )
                for i in need
            ]
            t0 = time.perf_counter()
            responses = self.planner.plan_batch(requests)  # PlannerUnavailable propagates
            stats = self.planner_stats
            stats.latency_s += time.perf_counter() - t0
            stats.calls += 1
            stats.answered += 1
            stats.requests += len(requests)
            again = False
            for i, resp in zip(need, responses):
                again_i, installed = self._install(i, trackers[i], resp)
                again |= again_i
                if installed:
                    changed.add(i)
            if not again:
                break
        for i in changed:
            self._set_text(i)

    def _install(self, i: int, tracker: SubgoalTracker, resp: PlanResponse | PlanError) -> tuple[bool, bool]:
        """One answer at slot i's open boundary: (ask again: the subgoal already held, installed)."""
        stats = self.planner_stats
        if isinstance(resp, PlanError):
            no_plan = is_no_plan(resp)
            if no_plan:
                stats.no_plan += 1
            else:
                stats.errors += 1
            wait = tracker.plan_failed()
            # A "no plan" is an answer (the agent destroyed the box), counted in the log's
            # planner/no_plan column; thousands a run at WARNING would bury real errors.
            log.log(
                logging.INFO if no_plan else logging.WARNING,
                "planner error for env slot %d (%s): %s %s; asking again in %d steps",
                i, self.env_ids[i], resp.error, resp.detail, wait,
            )
            return False, False
        try:
            return tracker.set_plan(resp.subgoal, resp.plan), True
        except ValueError as exc:
            stats.errors += 1
            log.warning("unusable plan for env slot %d: %s", i, exc)
            return False, False

    def frontier(self) -> dict[str, int]:
        """Per env id, the vector step at which its oldest running episode began: every episode
        of that env begun before it has finished."""
        out: dict[str, int] = {}
        for env_id, started in zip(self.env_ids, self._started):
            out[env_id] = min(started, out.get(env_id, started))
        return out

    def close(self) -> None:
        if self._async is not None:
            self._async.close()
        for env in self.envs:
            env.close()


def assign_env_ids(envs: list[str], weights: list[float], num_envs: int) -> list[str]:
    """Env id of every vector slot, in proportion to `weights` (largest-remainder rounding).

    Every env gets at least one slot. The slots are interleaved so that any prefix of the
    vector has roughly the mix.
    """
    if not envs:
        raise ValueError("at least one env is needed")
    if num_envs < len(envs):
        raise ValueError(f"{len(envs)} envs need at least as many vector slots, got {num_envs}")
    w = np.asarray(weights if weights else [1.0] * len(envs), dtype=np.float64)
    if (w <= 0).any():
        raise ValueError(f"env weights must be > 0, got {list(w)}")
    exact = w / w.sum() * num_envs
    counts = np.maximum(np.floor(exact).astype(int), 1)
    while counts.sum() > num_envs:
        counts[np.argmax(counts)] -= 1
    order = np.argsort(-(exact - np.floor(exact)), kind="stable")
    k = 0
    while counts.sum() < num_envs:
        counts[order[k % len(envs)]] += 1
        k += 1
    # Interleave: slot s goes to the env whose quota is least used so far.
    slots: list[str] = []
    used = np.zeros(len(envs))
    for _ in range(num_envs):
        j = int(np.argmin(np.where(used < counts, used / counts, np.inf)))
        slots.append(envs[j])
        used[j] += 1
    return slots
