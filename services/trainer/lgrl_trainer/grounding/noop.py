"""The no-op penalty: a small cost for an action that changes nothing in the world.

Most failed zero-shot episodes are loops of one such action (results/keycorridor/diagnosis.md,
"The failed episodes, step by step"): `forward` into a wall for the rest of the episode, `pickup`
facing the floor. In the training envs such an action costs only the step it wastes, which the
LGRL reward's time terms price at a fraction of a percent. A fixed cost per no-op prices the
waste where it happens (`train --noop-penalty`; in the diagnosis it did not help, see there).

An action changes nothing when the agent's cell, its direction, what it carries and the cell
in front of it (its object's type, colour and state) are all as they were: Minigrid's actions act
on the agent and the cell it faces only. A step that ends the episode is never a no-op (GoTo's
`done` at the target).
"""

from __future__ import annotations

from typing import Any

from lgrl_trainer.grounding.world import base_env

Signature = tuple[Any, ...]


def action_signature(env) -> Signature:
    """What an action of the agent can change, in `env` as it is now."""
    u = base_env(env)
    front = u.grid.get(*u.front_pos)
    return (int(u.agent_pos[0]), int(u.agent_pos[1]), int(u.agent_dir), id(u.carrying),
            None if front is None else tuple(front.encode()))


class NoopPenalty:
    """The penalty of one env's episodes: `reset` at each episode start, `step` after each step."""

    def __init__(self, coef: float) -> None:
        if coef < 0:
            raise ValueError(f"no-op penalty must be >= 0, got {coef}")
        self.coef = coef
        self._before: Signature | None = None

    def reset(self, env) -> None:
        self._before = action_signature(env)

    def step(self, env, terminated: bool) -> float:
        """-coef if the step just taken changed nothing and did not end the episode, else 0."""
        after = action_signature(env)
        noop = not terminated and after == self._before
        self._before = after
        return -self.coef if noop else 0.0
