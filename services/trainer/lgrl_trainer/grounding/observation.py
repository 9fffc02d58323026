"""Minigrid's egocentric observation, the same bits at a fraction of the cost.

`MiniGridEnv.gen_obs` is about 90% of a Minigrid step: it builds a fresh `Grid` slice (with a
new `Wall` object per out-of-grid cell), rotates it one to four times through `Grid.get/set`
(each with its asserts), runs `process_vis` on numpy booleans one element at a time and
encodes cell by cell into a numpy array. `egocentric_obs` computes the same dict
(`image`, `direction`, `mission`) straight from the world grid:

- the view's square of the world is cut out row by row with list slices (cells outside the
  grid read as a wall, as in `Grid.slice`), then reordered by a table per agent direction,
  derived once by running Minigrid's own `Grid.rotate_left` on labelled cells;
- visibility is `Grid.process_vis` on a flat Python list (same rule, same order);
- the image is written into a bytearray and wrapped by numpy once.

`install_fast_obs(env)` puts it in place of `env.gen_obs` on one env instance, only for env
classes that keep Minigrid's own `gen_obs`, `gen_obs_grid` and `get_view_exts`; any env that
changes how it observes keeps its own code. tests/trainer/test_observation.py checks the
images are bit-identical to Minigrid's over random episodes of many envs.
"""

from __future__ import annotations

import types
from functools import cache

import numpy as np
from minigrid.core.constants import OBJECT_TO_IDX
from minigrid.core.grid import Grid
from minigrid.core.world_object import Wall
from minigrid.minigrid_env import MiniGridEnv

_EMPTY = OBJECT_TO_IDX["empty"]
# Grid.slice puts a fresh grey Wall in every cell outside the grid; one shared instance encodes
# and blocks sight the same way, and is never handed out.
_OUTSIDE = Wall()


@cache
def view_table(view: int) -> tuple[tuple[tuple[int, int], ...], ...]:
    """For each agent_dir 0..3, the slice coordinates (i, j) of the cell shown at view index
    k = y * view + x, as gen_obs_grid's rotations place it (found by running them)."""
    tables = []
    for agent_dir in range(4):
        grid = Grid(view, view)
        for j in range(view):
            for i in range(view):
                grid.set(i, j, (i, j))  # a label in place of an object: rotate_left only moves cells
        for _ in range(agent_dir + 1):
            grid = grid.rotate_left()
        tables.append(tuple(grid.grid))
    return tuple(tables)


@cache
def _slice_order(view: int, agent_dir: int) -> tuple[int, ...]:
    """For each view index k, the row-major index j * view + i of the unrotated slice."""
    return tuple(j * view + i for i, j in view_table(view)[agent_dir])


def _world_square(world: list, width: int, height: int, top_x: int, top_y: int, view: int) -> list:
    """Grid.slice(top_x, top_y, view, view) as a flat row-major list: one list slice per row."""
    x0, x1 = max(top_x, 0), min(top_x + view, width)
    left, right = [_OUTSIDE] * (x0 - top_x), [_OUTSIDE] * (top_x + view - x1)
    out: list = []
    for y in range(top_y, top_y + view):
        if 0 <= y < height:
            start = y * width
            out += left
            out += world[start + x0 : start + x1]
            out += right
        else:
            out += [_OUTSIDE] * view
    return out


@cache
def _image_order(view: int) -> tuple[int, ...]:
    # The image is indexed [x, y] (Grid.encode's layout): byte block b holds view cell order[b].
    return tuple(y * view + x for x in range(view) for y in range(view))


def _visible(cells: list, view: int, agent_k: int) -> list[bool]:
    """Grid.process_vis on a flat row-major list of cells: the same sweeps in the same order."""
    mask = [False] * (view * view)
    mask[agent_k] = True
    for j in range(view - 1, -1, -1):
        row = j * view
        up = j > 0
        for k in range(row, row + view - 1):
            if not mask[k]:
                continue
            c = cells[k]
            if c is not None and not c.see_behind():
                continue
            mask[k + 1] = True
            if up:
                mask[k + 1 - view] = True
                mask[k - view] = True
        for k in range(row + view - 1, row, -1):
            if not mask[k]:
                continue
            c = cells[k]
            if c is not None and not c.see_behind():
                continue
            mask[k - 1] = True
            if up:
                mask[k - 1 - view] = True
                mask[k - view] = True
    return mask


def egocentric_obs(env: MiniGridEnv) -> dict:
    """What `MiniGridEnv.gen_obs(env)` returns, computed without building Grid objects."""
    grid = env.grid
    if type(grid) is not Grid:  # a grid class of its own may slice or rotate differently
        return MiniGridEnv.gen_obs(env)
    view = env.agent_view_size
    top_x, top_y, _, _ = env.get_view_exts()
    square = _world_square(grid.grid, grid.width, grid.height, top_x, top_y, view)
    cells = [square[s] for s in _slice_order(view, env.agent_dir)]
    agent_k = (view - 1) * view + view // 2
    # Visibility is decided with the world's own cell under the agent, before the carried
    # object is put there (gen_obs_grid's order).
    mask = None if env.see_through_walls else _visible(cells, view, agent_k)
    cells[agent_k] = env.carrying if env.carrying else None
    out = bytearray(3 * view * view)
    p = 0
    for k in _image_order(view):
        if mask is None or mask[k]:
            c = cells[k]
            if c is None:
                out[p] = _EMPTY
            else:
                out[p : p + 3] = c.encode()
        p += 3
    image = np.frombuffer(out, dtype=np.uint8).reshape(view, view, 3)
    return {"image": image, "direction": env.agent_dir, "mission": env.mission}


def has_stock_obs(env: MiniGridEnv) -> bool:
    """The env observes the way MiniGridEnv does (no override of the methods gen_obs uses)."""
    cls = type(env)
    return (
        isinstance(env, MiniGridEnv)
        and cls.gen_obs is MiniGridEnv.gen_obs
        and cls.gen_obs_grid is MiniGridEnv.gen_obs_grid
        and cls.get_view_exts is MiniGridEnv.get_view_exts
    )


def install_fast_obs(env: MiniGridEnv) -> bool:
    """Make `env.gen_obs` (used by its step and reset) the fast equivalent; False if the env's
    class observes in its own way, which it then keeps."""
    if not has_stock_obs(env):
        return False
    env.gen_obs = types.MethodType(egocentric_obs, env)
    return True
