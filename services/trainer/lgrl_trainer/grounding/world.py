"""WorldState from a live Minigrid env: the whole grid (`full`) or what the agent has seen (`partial`).

The partial view is accumulated from the agent's egocentric 7x7 observations. Cells the agent
saw keep their *current* content: in these envs only the agent changes the world, so what it
saw plus what it did is what it knows.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from minigrid.core.constants import DIR_TO_VEC, IDX_TO_COLOR, IDX_TO_OBJECT, STATE_TO_IDX
from minigrid.core.world_object import WorldObj
from minigrid.minigrid_env import MiniGridEnv

from lgrl_shared.schemas import DIRECTIONS, AgentPose, AgentState, ObjectRef, WorldObject, WorldState

Observability = Literal["partial", "full"]

_CELL_CODE = {
    "empty": ".",
    "floor": ".",
    "wall": "#",
    "door": "D",
    "key": "K",
    "ball": "A",
    "box": "B",
    "goal": "G",
    "lava": "V",
}
_COLORED = {"key", "ball", "box", "door"}


def base_env(env) -> MiniGridEnv:
    """The MiniGridEnv under any stack of wrappers."""
    return env.unwrapped


def view_cells(env: MiniGridEnv) -> tuple[np.ndarray, np.ndarray]:
    """Absolute (x, y) of every cell of the agent's view, as two (view, view) int arrays.

    The agent sits at view cell (view//2, view-1), facing "up" the view; view cell (i, j) lies
    (view-1-j) cells ahead and (i-view//2) cells to the right of it.
    """
    size = env.agent_view_size
    fx, fy = DIR_TO_VEC[env.agent_dir]
    rx, ry = -fy, fx
    i = np.arange(size)[:, None]
    j = np.arange(size)[None, :]
    ahead = size - 1 - j
    right = i - size // 2
    ax, ay = env.agent_pos
    return ax + fx * ahead + rx * right, ay + fy * ahead + ry * right


def visible_mask(env: MiniGridEnv, image: np.ndarray) -> np.ndarray:
    """(width, height) bool array of the cells the agent sees now, from its observation image.

    Minigrid encodes cells hidden by walls or closed doors as 'unseen' (0), so the image alone
    says what is visible; no second call to gen_obs_grid is needed. The image is the grid slice
    of `get_view_exts` turned left agent_dir + 1 times, so turning the mask back the other way
    and copying it into that slice places it (2x faster than indexing with view_cells).
    """
    size = env.agent_view_size
    top_x, top_y, _, _ = env.get_view_exts(size)
    seen = np.rot90(image[:, :, 0] != 0, k=env.agent_dir + 1)
    mask = np.zeros((env.width, env.height), dtype=bool)
    x0, y0 = max(top_x, 0), max(top_y, 0)
    x1, y1 = min(top_x + size, env.width), min(top_y + size, env.height)
    mask[x0:x1, y0:y1] = seen[x0 - top_x : x1 - top_x, y0 - top_y : y1 - top_y]
    return mask


class SeenMap:
    """Cells the agent has seen so far this episode; `update` after reset and after every step."""

    def __init__(self) -> None:
        self.seen: np.ndarray | None = None
        self.visible: np.ndarray | None = None

    def reset(self, env, image: np.ndarray) -> None:
        env = base_env(env)
        self.seen = np.zeros((env.width, env.height), dtype=bool)
        self.update(env, image)

    def update(self, env, image: np.ndarray) -> None:
        env = base_env(env)
        self.visible = visible_mask(env, image)
        self.seen |= self.visible


def _object_of(obj: WorldObj, x: int, y: int, visible: bool) -> WorldObject | None:
    if obj is None or obj.type in ("wall", "empty", "floor"):
        return None
    state = None
    if obj.type == "door":
        state = "locked" if obj.is_locked else ("open" if obj.is_open else "closed")
    color = obj.color if obj.type in _COLORED else None
    return WorldObject(type=obj.type, color=color, pos=(x, y), state=state, visible=visible)


def carried_ref(env) -> ObjectRef | None:
    obj = base_env(env).carrying
    if obj is None:
        return None
    return ObjectRef(type=obj.type, color=obj.color if obj.type in _COLORED else None)


def world_state(
    env,
    observability: Observability = "full",
    seen: SeenMap | None = None,
    env_id: str | None = None,
    start: AgentPose | None = None,
) -> WorldState:
    """Snapshot of `env` as the wire's WorldState.

    `partial` needs the episode's SeenMap; `full` marks every cell known. `visible` on each object
    comes from the SeenMap's current view when one is given. `start`: the agent's pose at the
    episode's start (the tracker keeps it), for BabyAI's location qualifiers.
    """
    env_u = base_env(env)
    if observability == "partial" and seen is None:
        raise ValueError("a partial WorldState needs the episode's SeenMap")
    known = seen.seen if observability == "partial" else None
    vis = seen.visible if seen is not None else None
    grid = env_u.grid
    rows: list[list[str]] = [["?"] * env_u.width for _ in range(env_u.height)]
    objects: list[WorldObject] = []
    for y in range(env_u.height):
        for x in range(env_u.width):
            if known is not None and not known[x, y]:
                continue
            obj = grid.get(x, y)
            rows[y][x] = "." if obj is None else _CELL_CODE.get(obj.type, ".")
            wo = _object_of(obj, x, y, bool(vis[x, y]) if vis is not None else True)
            if wo is not None:
                objects.append(wo)
    ax, ay = (int(v) for v in env_u.agent_pos)
    if rows[ay][ax] == "?":  # the agent knows its own cell; keep a door it stands in as 'D'
        rows[ay][ax] = "."
    return WorldState(
        env_id=env_id or _env_id(env),
        mission=env_u.mission,
        step=int(env_u.step_count),
        max_steps=int(env_u.max_steps),
        observability=observability,
        width=env_u.width,
        height=env_u.height,
        agent=AgentState(pos=(ax, ay), dir=DIRECTIONS[env_u.agent_dir], carrying=carried_ref(env)),
        start=start,
        objects=objects,
        cells=["".join(r) for r in rows],
    )


def _env_id(env) -> str:
    spec = getattr(env, "spec", None) or getattr(base_env(env), "spec", None)
    return spec.id if spec is not None else type(base_env(env)).__name__


def decode_cell(encoded: np.ndarray) -> tuple[str, str, str]:
    """(type, colour, state) names of one encoded observation cell; for tests and debugging."""
    t, c, s = (int(v) for v in encoded)
    states = {v: k for k, v in STATE_TO_IDX.items()}
    return IDX_TO_OBJECT[t], IDX_TO_COLOR[c], states.get(s, "open")
