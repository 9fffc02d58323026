"""Cell-level search on a WorldState's known grid: which cells the agent can reach, and which
obstacles (locked doors, movable objects) lie on the cheapest way to a cell.

The agent moves between 4-neighbour cells. Floor, the goal and open doors are free; a closed
(unlocked) door costs one extra action (toggle) and is otherwise free, since any executor opens
it on the way; a locked door, a key, a ball or a box is an obstacle that needs a subgoal of its
own; walls and lava are never crossed. Unseen cells ('?', partial observability) are assumed
free but cost a little more, so known ways are preferred and a target seen across an unexplored
patch still has a way to it.
"""

from __future__ import annotations

import heapq
from collections.abc import Iterable
from dataclasses import dataclass, field

from lgrl_shared.schemas import WorldObject, WorldState

Pos = tuple[int, int]

STEP_COST = 1
CLOSED_DOOR_COST = 1  # the toggle before walking through
UNSEEN_COST = 2
OBSTACLE_COST = 1000  # dearer than any detour on the grids planned here, so the way with fewest obstacles wins

_MOVABLE = frozenset({"key", "ball", "box"})


@dataclass
class GridModel:
    """A mutable copy of what the WorldState says about each cell, for planning "what if"."""

    width: int
    height: int
    codes: list[list[str]]  # codes[y][x], lgrl_shared.schemas.CELL_CODES
    objects: dict[Pos, WorldObject] = field(default_factory=dict)  # doors, keys, balls, boxes, goal
    # entry_cost of every cell, [y][x], built on first use; a plan runs several searches on one
    # grid, and a cell's cost changes only through remove_object and open_door, which update it.
    _costs: list[list[int | None]] | None = field(default=None, repr=False, compare=False)

    @classmethod
    def from_world(cls, world: WorldState) -> GridModel:
        if world.cells is None:
            raise ValueError("the rule planner needs WorldState.cells (the known grid)")
        codes = [list(row) for row in world.cells]
        objects: dict[Pos, WorldObject] = {}
        for obj in world.objects:
            pos = (int(obj.pos[0]), int(obj.pos[1]))
            if obj.type in ("wall", "lava"):
                continue
            objects[pos] = obj
        return cls(width=world.width, height=world.height, codes=codes, objects=objects)

    def code(self, pos: Pos) -> str:
        return self.codes[pos[1]][pos[0]]

    def inside(self, pos: Pos) -> bool:
        return 0 <= pos[0] < self.width and 0 <= pos[1] < self.height

    def neighbours(self, pos: Pos) -> Iterable[Pos]:
        x, y = pos
        for n in ((x + 1, y), (x, y + 1), (x - 1, y), (x, y - 1)):
            if self.inside(n):
                yield n

    def remove_object(self, pos: Pos) -> None:
        """The object at pos was picked up (and dropped somewhere it blocks nothing)."""
        self.objects.pop(pos, None)
        self.codes[pos[1]][pos[0]] = "."
        self._recost(pos)

    def open_door(self, pos: Pos) -> None:
        door = self.objects[pos]
        self.objects[pos] = door.model_copy(update={"state": "open"})
        self._recost(pos)

    def _recost(self, pos: Pos) -> None:
        if self._costs is not None:
            self._costs[pos[1]][pos[0]] = self.entry_cost(pos)

    def entry_costs(self) -> list[list[int | None]]:
        """entry_cost of every cell, [y][x] (kept up to date; do not change it)."""
        if self._costs is None:
            self._costs = [[self.entry_cost((x, y)) for x in range(self.width)] for y in range(self.height)]
        return self._costs

    def entry_cost(self, pos: Pos) -> int | None:
        """Cost of stepping into pos; None if it can never be entered."""
        code = self.code(pos)
        if code in ("#", "V"):
            return None
        if code == "?":
            return STEP_COST + UNSEEN_COST
        if code in (".", "G"):
            return STEP_COST
        obj = self.objects.get(pos)
        if code == "D" and obj is not None:
            if obj.state == "open":
                return STEP_COST
            if obj.state == "closed":
                return STEP_COST + CLOSED_DOOR_COST
            return STEP_COST + OBSTACLE_COST  # locked
        return STEP_COST + OBSTACLE_COST  # key, ball, box

    def is_obstacle(self, pos: Pos) -> bool:
        code = self.code(pos)
        if code in ("K", "A", "B"):
            return True
        obj = self.objects.get(pos)
        return code == "D" and obj is not None and obj.state == "locked"


@dataclass(frozen=True)
class Way:
    """The cheapest way from the agent to a cell next to a target; `obstacles` in the order met."""

    cells: list[Pos]  # from the agent's cell (excluded) to the cell next to the target (included)
    obstacles: list[Pos]
    unseen: int  # unseen cells on the way
    cost: int


def cheapest_way(grid: GridModel, start: Pos, target: Pos) -> Way | None:
    """Dijkstra from start to any cell 4-adjacent to target (the agent then faces it).

    Obstacles may be crossed at OBSTACLE_COST each, so the way with the fewest obstacles wins and
    the first obstacle on it is the next thing to deal with. None if the target is walled off.
    """
    approach = set(grid.neighbours(target))
    if start in approach:
        return Way(cells=[], obstacles=[], unseen=0, cost=0)
    costs = grid.entry_costs()
    w, h = grid.width, grid.height
    dist: dict[Pos, int] = {start: 0}
    prev: dict[Pos, Pos] = {}
    heap: list[tuple[int, Pos]] = [(0, start)]
    goal: Pos | None = None
    while heap:
        d, pos = heapq.heappop(heap)
        if d > dist[pos]:
            continue
        if pos in approach:
            goal = pos
            break
        x, y = pos
        for n in ((x + 1, y), (x, y + 1), (x - 1, y), (x, y - 1)):
            if not (0 <= n[0] < w and 0 <= n[1] < h) or n == target:
                continue
            c = costs[n[1]][n[0]]
            if c is None:
                continue
            nd = d + c
            if nd < dist.get(n, 1 << 60):
                dist[n] = nd
                prev[n] = pos
                heapq.heappush(heap, (nd, n))
    if goal is None:
        return None
    cells = [goal]
    while cells[-1] in prev and prev[cells[-1]] != start:
        cells.append(prev[cells[-1]])
    cells.reverse()
    obstacles = [c for c in cells if grid.is_obstacle(c)]
    unseen = sum(1 for c in cells if grid.code(c) == "?")
    return Way(cells=cells, obstacles=obstacles, unseen=unseen, cost=dist[goal])


def reachable(grid: GridModel, start: Pos, *, through_unseen: bool = False) -> set[Pos]:
    """Cells the agent can walk to without dealing with any obstacle (closed doors are opened)."""
    seen = {start}
    stack = [start]
    costs = grid.entry_costs()
    while stack:
        pos = stack.pop()
        for n in grid.neighbours(pos):
            if n in seen:
                continue
            c = costs[n[1]][n[0]]
            if c is None or c >= OBSTACLE_COST:
                continue
            if grid.code(n) == "?" and not through_unseen:
                continue
            seen.add(n)
            stack.append(n)
    return seen


def frontier(grid: GridModel, region: set[Pos]) -> list[Pos]:
    """Cells of the region next to an unseen cell: where exploring can go on."""
    return [p for p in sorted(region) if any(grid.code(n) == "?" for n in grid.neighbours(p))]
