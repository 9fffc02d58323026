"""The subgoal tracker: one per env, owned by the rollout loop (not a wrapper, so vector loops stay flat).

It holds the current subgoal and the remaining plan, checks completion after every env step,
pays the reward of the configured scheme, counts subgoals and steps, and says when the planner
must be asked again (`needs_plan`).

Contract, per env:

    obs, _ = env.reset(seed=...)
    tracker.reset(env, obs)                       # binds env; needs_plan is True
    while tracker.needs_plan:                     # episode start and every subgoal boundary
        resp = planner(tracker.world_state(), tracker.history)
        tracker.set_plan(resp.subgoal, resp.plan) # True: already done, ask again
    obs, r, term, trunc, _ = env.step(action)     # the env as it is right after the step,
    st = tracker.step(env, obs, r, term, trunc)   # before any reset
    if term or trunc: obs = <first obs of the next episode>; tracker.reset(env, obs)

With a gymnasium vector env in the default next-step autoreset mode, the done step returns
the terminal state and the *following* step() call returns the reset observation: call
`reset(env, obs)` with that observation, and do not call `step` for it. `step` after a done
step without a reset raises.

Subgoals that already hold when they are set (search for a key already in view):
- a new one counts as completed there (history, subgoals_done, and in i and n of later
  subgoals) but pays nothing, since no action achieved it; `set_plan` returns True and the
  planner must be asked again. Paying it would let a planner that answers done subgoals feed
  the agent reward for standing still.
- one equal to the subgoal just completed means the planner has nothing new (GoToDoor: the
  agent faces the door and must still emit `done`): it is *held* for the rest of the episode,
  shown to the policy, never checked or paid again, and the planner is not asked again.
  `set_plan` returns False.
The number of completions per episode is capped at `max_subgoals` (the wire's history limit).

Cost: `step` builds no WorldState. It updates the SeenMap only under `partial` (the accumulated
view is what a partial WorldState needs); a search reads the observation image directly
(CompletionCheck.seen_in); the other verbs look at the grid's few relevant cells.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from lgrl_shared.schemas import DIRECTIONS, MAX_HISTORY, AgentPose, Subgoal, WorldState
from lgrl_trainer.grounding.completion import CompletionCheck
from lgrl_trainer.grounding.locations import StartLocations, mentions_location
from lgrl_trainer.grounding.missions import mission_supported
from lgrl_trainer.grounding.rewards import REWARD_MODES, RewardConfig, RewardMode, mission_reward, subgoal_reward
from lgrl_trainer.grounding.noop import NoopPenalty
from lgrl_trainer.grounding.shaping import DistanceShaping
from lgrl_trainer.grounding.world import Observability, SeenMap, base_env, world_state


class TrackerStep(NamedTuple):
    """What one env step meant (a NamedTuple: one is built every env step, and it is
    cheaper to build than a frozen dataclass, about half the cost)."""

    reward: float
    """The agent's reward: the env's under `minigrid`; r_m + subgoal shares under `lgrl`."""
    completed: Subgoal | None
    """The subgoal this step completed, if any (completions at set_plan are reported there)."""
    needs_plan: bool
    """Ask the planner before the next step (never after a done step: reset first)."""
    success: bool
    """terminated with a positive env reward: Minigrid's success."""
    subgoals_done: int
    episode_steps: int


def _image(obs) -> np.ndarray:
    return obs["image"] if isinstance(obs, dict) else obs


class SubgoalTracker:
    """Subgoal state of one env's episodes. See the module docstring for the call contract.

    reward_mode: "minigrid" pays the env's reward; "lgrl" pays the LGRL mission and subgoal terms.
        Subgoals are tracked under both (reasoning-only shows them to the policy).
    observability: what `world_state` gives the planner: "partial" (seen so far) or "full".
    planning: False for the `base` method: no subgoals, `needs_plan` is never True.
    max_subgoals: completions per episode after which the planner is no longer asked.
    env_id: the WorldState's env_id; taken from the env's spec when None.
    """

    def __init__(
        self,
        reward_mode: RewardMode = "lgrl",
        observability: Observability = "full",
        reward_cfg: RewardConfig = RewardConfig(),
        max_subgoals: int = MAX_HISTORY,
        planning: bool = True,
        env_id: str | None = None,
    ) -> None:
        if reward_mode not in REWARD_MODES:
            raise ValueError(f"unknown reward_mode {reward_mode!r}; use one of {', '.join(REWARD_MODES)}")
        if observability not in ("partial", "full"):
            raise ValueError(f"unknown observability {observability!r}; use 'partial' or 'full'")
        if not 1 <= max_subgoals <= MAX_HISTORY:
            raise ValueError(f"max_subgoals must be in 1..{MAX_HISTORY} (the wire's history limit), got {max_subgoals}")
        self.reward_mode = reward_mode
        self.observability = observability
        self.reward_cfg = reward_cfg
        self.max_subgoals = max_subgoals
        self.planning = planning
        self.env_id = env_id
        self._lgrl = reward_mode == "lgrl"
        shaped = self._lgrl and reward_cfg.distance_shaping > 0
        self._shaping = DistanceShaping(reward_cfg.distance_shaping, reward_cfg.gamma) if shaped else None
        self._noop = NoopPenalty(reward_cfg.noop_penalty) if self._lgrl and reward_cfg.noop_penalty > 0 else None
        self._partial = observability == "partial"
        self._env = None
        self._seen = SeenMap()
        self._image: np.ndarray | None = None
        self._check: CompletionCheck | None = None
        self._plan: list[Subgoal] = []
        self._held = False
        self._done = True
        self.history: list[Subgoal] = []
        """Completed subgoals of this episode, oldest first (PlanRequest.history)."""
        self.needs_plan = False
        self.subgoals_done = 0
        self.planner_calls = 0
        """set_plan calls this episode."""
        self.episode_steps = 0
        self._retry_at: int | None = None
        self._failures = 0
        self._paid: set[tuple[str, str, str | None]] = set()
        self._mission = ""
        self._deferred: tuple[int, int] | None = None
        self._start: AgentPose | None = None
        self.locations = StartLocations()
        """BabyAI's "in front of you" etc. of this episode, fixed at reset (lgrl_trainer.grounding.locations)."""

    # -- episode boundaries -------------------------------------------------------------------

    def reset(self, env, obs) -> None:
        """Start a new episode on `env` from its first observation (dict or image)."""
        image = _image(obs)
        env_u = base_env(env)
        view = env_u.agent_view_size
        if image.shape[:2] != (view, view):
            raise ValueError(
                f"the tracker needs the egocentric {view}x{view} observation image, got shape {image.shape}"
            )
        self._env = env
        self._image = image
        if self._partial:
            self._seen.reset(env_u, image)
        self._check = None
        self._plan = []
        self._held = False
        self._done = False
        self.history = []
        self.needs_plan = self.planning
        self.subgoals_done = 0
        self.planner_calls = 0
        self.episode_steps = int(env_u.step_count)
        self._retry_at = None
        self._failures = 0
        self._paid = set()
        self._mission = str(env_u.mission).strip().lower()
        self._deferred: tuple[int, int] | None = None  # (i, n) of the mission-equal subgoal, paid on success
        # The start pose goes to the planner only for missions that can name locations: in any
        # other WorldState it would make equal situations of different episodes look different
        # to the planner's cache.
        located = self.planning and mentions_location(self._mission)
        self._start = AgentPose(pos=(int(env_u.agent_pos[0]), int(env_u.agent_pos[1])), dir=DIRECTIONS[env_u.agent_dir]) if located else None
        self.locations.reset(env_u, needed=located)
        if self._shaping is not None:
            self._shaping.reset(env_u)
        if self._noop is not None:
            self._noop.reset(env_u)

    # -- planner side ---------------------------------------------------------------------------

    @property
    def subgoal(self) -> Subgoal | None:
        return self._check.subgoal if self._check is not None else None

    @property
    def subgoal_text(self) -> str:
        """The text the policy sees: the current subgoal's canonical text, "" when there is none."""
        return self._check.subgoal.text if self._check is not None else ""

    @property
    def plan(self) -> list[Subgoal]:
        """The remaining plan as the planner last gave it, current subgoal first."""
        return list(self._plan)

    @property
    def held(self) -> bool:
        """The current subgoal repeats the one just completed and is held to the episode's end."""
        return self._held

    @property
    def backing_off(self) -> bool:
        """The planner's last answer at a boundary was an error, and it is not asked again until
        the wait `plan_failed` set has passed."""
        return self._retry_at is not None

    @property
    def done(self) -> bool:
        """The episode ended (or none began): reset before the next step."""
        return self._done

    def world_state(self, env=None) -> WorldState:
        """What to send the planner now, under the configured observability."""
        env = self._bound(env)
        if self._partial:
            return world_state(env, "partial", self._seen, env_id=self.env_id, start=self._start)
        view = SeenMap()  # full grid; only the current view's `visible` flags come from it
        view.reset(env, self._image)
        return world_state(env, "full", view, env_id=self.env_id, start=self._start)

    def set_plan(self, subgoal: Subgoal, plan: Sequence[Subgoal] | None = None) -> bool:
        """Install the planner's answer: `subgoal` and the remaining plan starting with it.

        Returns True when the subgoal already holds: it is counted completed, unpaid, and the
        planner must be asked again (`needs_plan` stays True). A subgoal that already holds and
        repeats the one just completed is held instead (see the module docstring): returns False.
        Raises ValueError for a plan that does not start with `subgoal` or a subgoal that cannot
        be completed (see CompletionCheck); the tracker is then unchanged.
        """
        try:
            return self._set_plan(subgoal, plan)
        finally:
            self._sync_shaping()

    def _set_plan(self, subgoal: Subgoal, plan: Sequence[Subgoal] | None = None) -> bool:
        if not self.needs_plan:
            raise RuntimeError(
                "set_plan called while no plan is needed (a subgoal is in progress, the episode ended, "
                "planning is off or max_subgoals was reached)"
            )
        plan = list(plan) if plan else [subgoal]
        if plan[0] != subgoal:
            raise ValueError(f"the plan must start with the subgoal {subgoal.text!r}, starts with {plan[0].text!r}")
        check = CompletionCheck(subgoal, self._env, self.locations)
        self.planner_calls += 1
        self._plan = plan
        self._check = check
        if self._holds(check, self._env, self._image):
            if self.history and subgoal == self.history[-1] and len(plan) == 1:
                # The planner has nothing new: keep showing it, stop asking. Only when it is the
                # plan's last step: "open the purple door" repeated with more steps after it means
                # another purple door was passed on the way (a same-text door, not the end).
                self._held = True
                self.needs_plan = False
                return False
            self._complete(subgoal, pay=False)
            return True
        self.needs_plan = False
        return False

    def revise_plan(self, subgoal: Subgoal, plan: Sequence[Subgoal] | None = None) -> bool:
        """The planner's late answer for the boundary at which the caller went on with a
        provisional subgoal, the next one of the remaining plan (lgrl_trainer.rl.slot_planning).
        That subgoal is still in progress: nothing was completed or paid since the boundary, so
        the answer takes its place exactly as `set_plan` would have installed it then, against the
        world as it is now (same rules, same return value). Raises RuntimeError with no subgoal
        in progress."""
        if self.needs_plan or self._check is None or self._held:
            raise RuntimeError("revise_plan needs a (provisional) subgoal in progress; use set_plan at a boundary")
        provisional, plan_before = self._check, self._plan
        self._check = None
        self.needs_plan = True
        self.planner_calls -= 1  # the provisional subgoal was not an answer of the planner
        try:
            return self.set_plan(subgoal, plan)
        except ValueError:  # an unusable answer: keep going with the provisional subgoal
            self._check, self._plan, self.needs_plan = provisional, plan_before, False
            self.planner_calls += 1
            self._sync_shaping()
            raise

    def plan_failed(self) -> int:
        """The planner had no answer for this boundary (e.g. the agent destroyed the target box):
        stop asking and keep the current subgoal, if any, for 4, 8, 16, ... steps of this episode,
        then ask again. Returns the number of steps deferred. Without this a world the planner
        cannot plan for would be sent to it on every single step."""
        self.needs_plan = False
        if not mission_supported(self._mission):
            # The planner refused the mission itself (unsupported_mission): asking again later
            # cannot help, so this episode goes on without subgoals. Returns 0: no retry.
            self._retry_at = None
            return 0
        self._failures += 1
        wait = min(4 * 2 ** (self._failures - 1), 256)
        self._retry_at = self.episode_steps + wait
        return wait

    # -- every env step -------------------------------------------------------------------------

    def step(self, env, obs, env_reward: float, terminated: bool, truncated: bool) -> TrackerStep:
        """Account for one env step; `env` as it is right after the step, before any reset."""
        if self._done:
            raise RuntimeError(
                "step after the episode ended (or before the first reset): call reset(env, obs) "
                "with the new episode's first observation first"
            )
        env_u = base_env(env)
        image = _image(obs)
        self._image = image
        self.episode_steps = t_used = env_u.step_count
        check = self._check
        if self._partial:
            self._seen.update(env_u, image)
        success = bool(terminated) and env_reward > 0
        if self._lgrl:
            reward = mission_reward(success, t_used, env_u.max_steps, self.reward_cfg)
        else:
            reward = float(env_reward)
        completed = None
        if check is not None and not self._held and self._holds(check, env_u, image):
            completed = check.subgoal
            reward += self._complete(completed, pay=self._lgrl, success=success)
        if success and self._deferred is not None and self._lgrl:
            i, n = self._deferred
            reward += subgoal_reward(i, n, t_used, env_u.max_steps, self.reward_cfg)
            self._deferred = None
        if self._shaping is not None:
            reward += self._shaping.step(env_u, bool(terminated))
            self._sync_shaping()
        if self._noop is not None:
            reward += self._noop.step(env_u, bool(terminated))
        if self._retry_at is not None and t_used >= self._retry_at and completed is None:
            self._retry_at = None
            self.needs_plan = self.planning
        if terminated or truncated:
            self._done = True
            self.needs_plan = False
        return TrackerStep(
            reward=reward,
            completed=completed,
            needs_plan=self.needs_plan,
            success=success,
            subgoals_done=self.subgoals_done,
            episode_steps=t_used,
        )

    # -- internals ------------------------------------------------------------------------------

    def _complete(self, subgoal: Subgoal, pay: bool, success: bool = False) -> float:
        """Record the completion of the current subgoal; its LGRL share if `pay`, else 0.

        A subgoal whose text is the whole mission ("go to the red door" in GoToDoor) is paid with
        the mission, on success: where the mission ends with `done` (GoToDoor, GoToObject), paying
        it on arrival made the subgoal reward a prize of its own, and the agent learned to take
        it and never press `done` (a `done` anywhere else ends the episode; 0.01 success after
        250k frames and 0.0 after 2M, against base's 0.27 at 250k). Where reaching the subgoal
        is the success (a pickup mission), the step is the same and nothing changes.

        Each distinct subgoal pays at most once per episode. Without that rule the agent learns to
        undo its progress (drop the key, pick it up again: the planner re-issues the subgoal) and
        collects subgoal rewards without end; a 2M-frame UnlockPickup run did exactly that, at 26
        completions per episode. i and n count distinct subgoals only (paid or instantly complete),
        so repeats do not stretch T_i.
        """
        env_u = base_env(self._env)
        key = (subgoal.verb, subgoal.object.type, subgoal.object.color)
        share = 0.0
        if key not in self._paid:
            i = len(self._paid) + 1
            # n = subgoals counted before this one + the remaining plan, which still starts with it.
            n = len(self._paid) + len(self._plan)
            if pay and subgoal.text.strip().lower() == self._mission and not success:
                self._deferred = (i, n)
            elif pay:
                share = subgoal_reward(i, n, env_u.step_count, env_u.max_steps, self.reward_cfg)
            self._paid.add(key)
        self.history.append(subgoal)
        self._retry_at = None
        self.subgoals_done += 1
        self._plan = self._plan[1:]
        self._check = None
        self.needs_plan = self.planning and self.subgoals_done < self.max_subgoals
        return share

    def _sync_shaping(self) -> None:
        """Tell the shaping term which subgoal is now in force, in the state the agent acts in."""
        if self._shaping is not None and self._shaping.subgoal != self.subgoal:
            self._shaping.set_subgoal(self._env, self.subgoal)

    @staticmethod
    def _holds(check: CompletionCheck, env, image: np.ndarray) -> bool:
        # search reads the current view straight off the observation image (no mask to build)
        return check.seen_in(env, image) if check.needs_view else check.holds(env, image)

    def _bound(self, env):
        if env is None:
            if self._env is None:
                raise RuntimeError("no env yet: call reset(env, obs) first")
            return self._env
        return env
