"""When a subgoal is done: DESIGN.md's completion rules, checked on the live env after every step.

Rules (type and colour must match; a colour of None matches any colour):
    go_to   the object is in the cell in front of the agent. Goal cells are the exception: the
            agent stands on them (Minigrid's "get to the goal"), so `go to the goal` is done when
            the agent's own cell is a goal. Treating a goal in front as done would end the
            subgoal one step early, and the planner would answer `go to the goal` again.
    pick_up the agent carries it.
    drop    the agent does not carry such an object and one lies in the grid.
    open    doors: if the cell in front holds a matching door, that door decides (the agent
            just toggled it); otherwise every matching door must be open, and at least one must
            exist. "Every" keeps `open the door` from being done at once in a KeyCorridor where
            some other door already stands open. Boxes: Minigrid replaces a toggled box by its
            contents, so `open the box` is done when no matching box lies in the grid or is
            carried.
            With the env at hand when the check is made (the tracker passes it), a box is opened
            when fewer matching boxes lie in the grid than then: the rule for one box of many.
    close   doors as for open, with "not open" (closed or locked). Minigrid boxes cannot close.
    put_next (BabyAI's rule) the step the agent stops carrying the object, the object lies
            next to (4-adjacent) a matching target; only a drop does that.
A BabyAI location on an object ("in front of you") narrows the matching objects to those the
episode's start put there (lgrl_trainer.grounding.locations.StartLocations, passed as `locations`).
    search  the object is in the agent's current view, or the agent carries it (it knows where
            it is). The view is the `visible` mask of lgrl_trainer.grounding.world, or, cheaper, the
            observation image itself (`CompletionCheck.seen_in`).

The checks read `env.grid.grid` and the front cell directly and build no WorldState: the
rollout loop calls them once per env step. `CompletionCheck` resolves the rule for a subgoal
once, when the subgoal is set; `is_complete` is the one-shot form.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from minigrid.core.constants import COLOR_TO_IDX, OBJECT_TO_IDX
from minigrid.minigrid_env import MiniGridEnv

from lgrl_shared.schemas import Subgoal
from lgrl_trainer.grounding.locations import StartLocations
from lgrl_trainer.grounding.world import base_env, view_cells, visible_mask

# Minigrid agent_dir 0..3 -> (dx, dy) as plain ints (DIR_TO_VEC holds numpy arrays, slower to index).
_DIR_VEC: tuple[tuple[int, int], ...] = ((1, 0), (0, 1), (-1, 0), (0, -1))
_PICKABLE = frozenset({"key", "ball", "box"})
_OPENABLE = frozenset({"door", "box"})


def _matches(obj, obj_type: str, color: str | None) -> bool:
    return obj is not None and obj.type == obj_type and (color is None or obj.color == color)


def front_cell(env: MiniGridEnv):
    """The WorldObj (or None) in the cell the agent faces."""
    ax, ay = env.agent_pos
    dx, dy = _DIR_VEC[env.agent_dir]
    return env.grid.grid[(ay + dy) * env.width + ax + dx]


def own_cell(env: MiniGridEnv):
    """The WorldObj (or None) under the agent: a goal, lava or an open door it stands in."""
    ax, ay = env.agent_pos
    return env.grid.grid[ay * env.width + ax]


def current_view(env: MiniGridEnv) -> np.ndarray:
    """(width, height) bool mask of the cells the agent sees now, from Minigrid's own view.

    Slower than lgrl_trainer.grounding.world.visible_mask on an observation image (it regenerates the
    view); used only when the caller has no mask.
    """
    _, vis = env.gen_obs_grid()
    xs, ys = view_cells(env)
    inside = (xs >= 0) & (xs < env.width) & (ys >= 0) & (ys < env.height) & vis
    mask = np.zeros((env.width, env.height), dtype=bool)
    mask[xs[inside], ys[inside]] = True
    return mask


class CompletionCheck:
    """The completion test of one subgoal, resolved once; call it with the env after each step.

    Raises ValueError for a subgoal no Minigrid action can complete (pick up a door, close a
    box): the planner's grammar rejects those, so one reaching here is a planner bug. `env`, when
    given, is the env as the subgoal is set (the baseline of `open the box`); `locations` the
    episode's StartLocations, needed by subgoals whose objects carry a location.
    """

    def __init__(self, subgoal: Subgoal, env=None, locations: StartLocations | None = None) -> None:
        self.subgoal = subgoal
        self.obj_type: str = subgoal.object.type
        self.color: str | None = subgoal.object.color
        self.loc: str | None = subgoal.object.loc
        self.locations = locations
        if self.loc is not None and locations is None:
            raise ValueError(f"{subgoal.text!r} names a location: the check needs the episode's StartLocations")
        verb = subgoal.verb
        if verb in ("pick_up", "drop", "put_next") and self.obj_type not in _PICKABLE:
            raise ValueError(f"{subgoal.text!r}: a {self.obj_type} cannot be picked up or dropped")
        if verb in ("open", "close") and self.obj_type not in _OPENABLE:
            raise ValueError(f"{subgoal.text!r}: a {self.obj_type} cannot be opened or closed")
        if verb == "close" and self.obj_type == "box":
            raise ValueError(f"{subgoal.text!r}: Minigrid boxes cannot be closed")
        self._doors_grid = None  # the Grid whose matching doors are cached in _doors
        self._doors: list = []
        self.needs_view: bool = verb == "search" and self.loc is None
        """True when the check reads the current view (search): pass `visible`, or use seen_in."""
        self._boxes_at_start: int | None = None
        self._carried = False  # put_next: the object was carried since the subgoal was set
        if subgoal.target is not None:
            self.target = subgoal.target
        tests: dict[str, Callable[[MiniGridEnv, np.ndarray | None], bool]] = {
            "go_to": self._go_to_goal if self.obj_type == "goal" else self._go_to,
            "pick_up": self._pick_up,
            "drop": self._drop,
            "open": self._open_box if self.obj_type == "box" else self._door_open,
            "close": self._door_closed,
            "search": self._search,
            "put_next": self._put_next,
        }
        self._test = tests[verb]
        if verb == "open" and self.obj_type == "box" and env is not None:
            self._boxes_at_start = self._count(base_env(env))

    def __call__(self, env, visible: np.ndarray | None = None) -> bool:
        return self._test(base_env(env), visible)

    def _fits(self, obj) -> bool:
        """The subgoal's object: type, colour and (BabyAI) location."""
        if not _matches(obj, self.obj_type, self.color):
            return False
        return self.loc is None or self.locations.fits(obj, self.loc)

    def _go_to(self, env: MiniGridEnv, visible: np.ndarray | None) -> bool:
        return self._fits(front_cell(env))

    def _go_to_goal(self, env: MiniGridEnv, visible: np.ndarray | None) -> bool:
        return _matches(own_cell(env), self.obj_type, self.color)

    def _pick_up(self, env: MiniGridEnv, visible: np.ndarray | None) -> bool:
        return self._fits(env.carrying)

    def _in_grid(self, env: MiniGridEnv) -> bool:
        return any(self._fits(o) for o in env.grid.grid)

    def _count(self, env: MiniGridEnv) -> int:
        return sum(1 for o in env.grid.grid if self._fits(o))

    def _drop(self, env: MiniGridEnv, visible: np.ndarray | None) -> bool:
        return not self._fits(env.carrying) and self._in_grid(env)

    def _open_box(self, env: MiniGridEnv, visible: np.ndarray | None) -> bool:
        if self._fits(env.carrying):
            return False
        if self._boxes_at_start is not None:
            return self._count(env) < self._boxes_at_start
        return not self._in_grid(env)

    def _put_next(self, env: MiniGridEnv, visible: np.ndarray | None) -> bool:
        if self._fits(env.carrying):
            self._carried = True
            return False
        if not self._carried:
            return False
        self._carried = False
        # The drop put it in the front cell; the other ways to stop carrying (none in Minigrid
        # besides drop) leave nothing there that fits.
        ax, ay = env.agent_pos
        dx, dy = _DIR_VEC[env.agent_dir]
        fx, fy = ax + dx, ay + dy
        if not self._fits(env.grid.get(fx, fy)):
            return False
        t = self.target
        for nx, ny in ((fx + 1, fy), (fx - 1, fy), (fx, fy + 1), (fx, fy - 1)):
            if 0 <= nx < env.width and 0 <= ny < env.height:
                obj = env.grid.get(nx, ny)
                if _matches(obj, t.type, t.color) and (t.loc is None or (self.locations is not None and self.locations.fits(obj, t.loc))):
                    return True
        return False

    def _door_state(self, env: MiniGridEnv, want_open: bool) -> bool:
        front = front_cell(env)
        if self._fits(front):
            return front.is_open == want_open
        # No Minigrid action moves or removes a door, so the matching doors are found once per
        # grid (a reset builds a new Grid object).
        if self._doors_grid is not env.grid:
            self._doors = [o for o in env.grid.grid if self._fits(o)]
            self._doors_grid = env.grid
        return bool(self._doors) and all(d.is_open == want_open for d in self._doors)

    def _door_open(self, env: MiniGridEnv, visible: np.ndarray | None) -> bool:
        return self._door_state(env, want_open=True)

    def _door_closed(self, env: MiniGridEnv, visible: np.ndarray | None) -> bool:
        return self._door_state(env, want_open=False)

    def seen_in(self, env, image: np.ndarray) -> bool:
        """Search's rule read straight off the agent's egocentric observation `image`.

        The image holds exactly the cells in view (hidden ones are 'unseen') and, in the agent's
        own cell, what it carries, so this equals the mask-based check without building the mask.
        """
        hit = image[:, :, 0] == OBJECT_TO_IDX[self.obj_type]
        if self.color is not None:
            hit &= image[:, :, 1] == COLOR_TO_IDX[self.color]
        return bool(hit.any()) or _matches(base_env(env).carrying, self.obj_type, self.color)

    def _search(self, env: MiniGridEnv, visible: np.ndarray | None) -> bool:
        if self._fits(env.carrying):
            return True
        if visible is None:
            visible = current_view(env)
        w = env.width
        return any(self._fits(o) and visible[i % w, i // w] for i, o in enumerate(env.grid.grid))

    def holds(self, env, image: np.ndarray) -> bool:
        """The check with the agent's observation image at hand: a search reads its view from it."""
        if self.needs_view:
            return self.seen_in(env, image)
        if self.subgoal.verb == "search":  # with a location: the mask, then identity
            return self(env, visible_mask(base_env(env), image))
        return self(env)


def is_complete(env, subgoal: Subgoal, visible: np.ndarray | None = None, locations: StartLocations | None = None) -> bool:
    """Whether `subgoal` holds in `env` now (any wrapper stack). `visible`: the (width, height)
    mask of the current view, used by search only; computed from the env when None."""
    return CompletionCheck(subgoal, locations=locations)(env, visible)
