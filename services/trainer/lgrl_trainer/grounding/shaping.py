"""Distance shaping: a potential-based term that pays each step towards the subgoal's object.

The LGRL reward pays a subgoal once, when it completes, and by then the credit for the steps
that led there is spread thin by the discount: the agents learn to complete subgoals but walk
softly, a third of their steps off every shortest path (results/keycorridor/diagnosis.md,
"Closing in on what it sees"). This term pays the walk itself, as a potential difference
(Ng, Harada, Russell 1999), which leaves the best policy what it was:

    Phi(s, g) = -coef * cost(s, g)     cost: fewest actions from s to face g's object
    F_t       = gamma * Phi(s_t+1, g_t+1) - Phi(s_t, g_t)

cost comes from the whole grid (`executor.facing_costs`), the privileged view the rule
planner trains with; the policy never sees it, and evaluation does not use it. Phi is 0 for
subgoals without an object to face (drop, search) and once the episode has ended.

The subgoal g_t+1 is set by the planner only after step t is paid, so the change of subgoal,
Phi(s', g_new) - Phi(s', g_old), is added to step t+1's term instead of gamma times it to step
t's: the discounted return is the same, and the action taken at t+1 plays no part in it. A time
limit is not an end: the state keeps its potential there, as the value bootstrapped from it
assumes.
"""

from __future__ import annotations

from lgrl_shared.schemas import Subgoal
from lgrl_trainer.grounding.executor import facing_costs
from lgrl_trainer.grounding.world import base_env

SHAPED_VERBS = ("go_to", "pick_up", "open", "close", "put_next")


class DistanceShaping:
    """The shaping term of one env's episodes. `step` after each env step, `set_subgoal` after
    each planner answer, `reset` at each episode start."""

    def __init__(self, coef: float, gamma: float) -> None:
        if coef < 0:
            raise ValueError(f"distance shaping coefficient must be >= 0, got {coef}")
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], got {gamma}")
        self.coef = coef
        self.gamma = gamma
        self._subgoal: Subgoal | None = None
        self._costs: dict | None = None
        self._costs_for: tuple | None = None
        self._doors: list = []  # the episode's doors, found once: they open and unlock, never move
        self._phi = 0.0  # Phi(s_t, g_t): the state the agent acts in, with the subgoal in force
        self._carry = 0.0  # a change of subgoal, to be paid with the next step

    @property
    def subgoal(self) -> Subgoal | None:
        return self._subgoal

    def reset(self, env) -> None:
        """A new episode begins on `env`."""
        self._subgoal, self._costs, self._costs_for = None, None, None
        self._doors = [o for o in base_env(env).grid.grid if o is not None and o.type == "door"]
        self._phi = self._carry = 0.0

    def set_subgoal(self, env, subgoal: Subgoal | None) -> None:
        """The planner set `subgoal` in the state the agent is in now."""
        old = self._phi
        self._subgoal = subgoal
        self._phi = self.potential(env)
        self._carry += self._phi - old

    def step(self, env, terminated: bool) -> float:
        """F for the step just taken (env as it is after it), the carried subgoal change included."""
        after = 0.0 if terminated else self.potential(env)
        f = self.gamma * after - self._phi + self._carry
        self._phi, self._carry = after, 0.0
        return f

    def _grid_state(self, env_u) -> tuple:
        """What changes the costs in the paper's envs: what the agent holds, and each door's state.
        (An object put down moves only by way of the agent's hands, which this sees.)"""
        return id(env_u.carrying), tuple((d.is_open, d.is_locked) for d in self._doors)

    def potential(self, env) -> float:
        """Phi(s, g) for the env as it is and the subgoal in force."""
        g = self._subgoal
        if g is None or self.coef == 0 or g.verb not in SHAPED_VERBS:
            return 0.0
        u = base_env(env)
        key = (g.verb, g.object.type, g.object.color, self._grid_state(u))
        if key != self._costs_for:
            self._costs = facing_costs(u, g.object, g.verb)
            self._costs_for = key
        if self._costs is None:
            return 0.0
        cost = self._costs.get((int(u.agent_pos[0]), int(u.agent_pos[1]), int(u.agent_dir)))
        return 0.0 if cost is None else -self.coef * cost
