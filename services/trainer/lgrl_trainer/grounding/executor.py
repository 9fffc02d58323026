"""The scripted executor: turns the current subgoal into Minigrid actions by shortest paths.

It plans over (x, y, direction) states with unit-cost actions (turn left, turn right, forward),
on the grid it knows: the whole grid under `full`, only the cells seen so far under `partial`
(the same view the planner gets). A closed door on the way is opened (toggle, then forward); a
locked one only with its key in hand. Keys, balls, boxes, walls and lava are never walked into.
The action sequence is kept while the world it was planned on holds (same subgoal, same known
cells, same object in hand, the agent where the plan expected it) and planned again otherwise.

What each subgoal asks for:
  go_to / pick_up / open / close: stand facing the object, then done / pickup / toggle / toggle
    (go to the goal: step onto it, which is how the env ends);
  drop: stand facing a free cell that blocks nothing still needed, then drop;
  search: under partial, walk until an unseen cell is in front (the view then grows); an object
    already known is looked at as by go_to.
  put_next: pick the object up first if it is not carried, then stand facing a bare floor cell
    next to a matching target, and drop.
Objects with a BabyAI location ("the ball on your left") are those the episode's start put there
(lgrl_trainer.grounding.locations). Before stepping forward the executor checks the cell in front on the
live env: objects that move by themselves (Dynamic-Obstacles' balls) make it plan again rather
than walk into them.
"""

from __future__ import annotations

import heapq
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from minigrid.core.constants import DIR_TO_VEC

from lgrl_shared.grammar import parse_mission
from lgrl_shared.schemas import ObjectRef, Subgoal
from lgrl_trainer.grounding.locations import StartLocations, mentions_location
from lgrl_trainer.grounding.world import Observability, SeenMap, base_env

LEFT, RIGHT, FORWARD, PICKUP, DROP, TOGGLE, DONE = range(7)

# Cell kinds on the executor's grid.
FREE, CLOSED, LOCKED, BLOCKED, UNSEEN = range(5)

# Toggling a door ends MiniGrid-GoToDoor/GoToObject episodes, so a go_to crosses a door only when
# there is no other way.
GO_TO_DOOR_PENALTY = 50
DOOR_NEAR_DROP_PENALTY = 4  # a dropped object next to a door narrows the way through it
CUT_OFF_DROP_PENALTY = 6  # a drop that cuts cells off the agent's region, none of them needed
AVOID_DROP_PENALTY = 1000  # dropping an object back where it was picked up (it lay in the way there)


@dataclass
class _Grid:
    """The executor's picture of the world at one step."""

    width: int
    height: int
    kind: list[int]  # index y * width + x
    objs: list  # the WorldObj (or None) in each known cell; None where unseen


def _known_grid(env, seen: SeenMap | None) -> _Grid:
    u = base_env(env)
    w, h = u.width, u.height
    cells = u.grid.grid
    known = seen.seen if seen is not None else None
    kind = [FREE] * (w * h)
    objs: list = [None] * (w * h)
    for i, obj in enumerate(cells):
        x, y = i % w, i // w
        if known is not None and not known[x, y]:
            kind[i] = UNSEEN
            continue
        objs[i] = obj
        if obj is None or obj.type in ("floor", "goal"):
            continue
        if obj.type == "door":
            kind[i] = FREE if obj.is_open else (LOCKED if obj.is_locked else CLOSED)
        else:
            kind[i] = BLOCKED
    ax, ay = u.agent_pos
    kind[ay * w + ax] = FREE if kind[ay * w + ax] == UNSEEN else kind[ay * w + ax]
    return _Grid(w, h, kind, objs)


@dataclass
class _Path:
    actions: list[int]
    states: list[tuple[int, int, int]]  # the state before each action


@dataclass
class ScriptedExecutor:
    """A shortest-path agent that follows the planner's subgoals (see the module docstring)."""

    observability: Observability = "full"
    seen: SeenMap = field(default_factory=SeenMap)
    stuck: bool = False  # set when the last act found no way to do the subgoal
    _path: _Path | None = None
    _path_key: tuple | None = None
    _door_penalty: int = 0
    _picked_from: int | None = None  # the cell the carried object was picked up from
    locations: StartLocations = field(default_factory=StartLocations)

    def reset(self, env, obs: dict) -> None:
        self.seen.reset(env, obs["image"])
        self._path = None
        self._path_key = None
        self._picked_from = None
        self.stuck = False
        mission = base_env(env).mission
        try:
            parsed = parse_mission(mission)
            goes_to_object = parsed.kind == "go_to" and not parsed.reaches_goal
        except ValueError:
            goes_to_object = False
        self._door_penalty = GO_TO_DOOR_PENALTY if goes_to_object else 0
        self.locations.reset(env, needed=mentions_location(mission))

    def act(self, env, obs: dict, subgoal: Subgoal | None, plan: Sequence[Subgoal] = ()) -> int:
        """The next action for `subgoal`; `plan` (the remaining plan, first = subgoal) tells a drop
        what must stay reachable. With no subgoal the agent turns in place."""
        self.seen.update(env, obs["image"])
        if subgoal is None:
            self.stuck = True
            return LEFT
        u = base_env(env)
        state = (int(u.agent_pos[0]), int(u.agent_pos[1]), int(u.agent_dir))
        carrying = (u.carrying.type, u.carrying.color) if u.carrying is not None else None
        key = (subgoal.text, carrying, int(self.seen.seen.sum()) if self._partial else 0)
        if (
            self._path is None or key != self._path_key or not self._path.states or self._path.states[0] != state
            or (self._path.actions and self._path.actions[0] == FORWARD and not _front_free(u))
        ):
            self._path = self._plan(env, state, subgoal, plan)
            self._path_key = key
        self.stuck = self._path is None
        if self._path is None or not self._path.actions:
            self._path = None
            return LEFT
        self._path.states.pop(0)
        action = self._path.actions.pop(0)
        if action == PICKUP:
            dx, dy = DIR_TO_VEC[state[2]]
            self._picked_from = (state[1] + int(dy)) * u.width + state[0] + int(dx)
        return action

    # -- planning ---------------------------------------------------------------------------

    @property
    def _partial(self) -> bool:
        return self.observability == "partial"

    def _plan(self, env, state: tuple[int, int, int], subgoal: Subgoal, plan: Sequence[Subgoal]) -> _Path | None:
        grid = _known_grid(env, self.seen if self._partial else None)
        carried = base_env(env).carrying
        key_color = carried.color if carried is not None and carried.type == "key" else None
        door_penalty = self._door_penalty
        search = _Search(grid, key_color, door_penalty)
        verb, ref = subgoal.verb, subgoal.object
        locs = self.locations

        if verb == "drop":
            # Not back where it was picked up from: it was moved because it lay in the way there.
            avoid = {self._picked_from} if self._picked_from is not None else set()
            return search.drop_path(state, _needed_cells(grid, plan[1:] if plan else (), self._partial, locs), avoid)
        if verb == "put_next":
            if carried is not None and _fits(carried, ref, locs):
                spots = _cells_next_to(grid, _matching_cells(grid, subgoal.target, locs=locs))
                return self._path_to(grid, key_color, state, spots, [DROP])
            verb = "pick_up"  # fetch it first
        if verb == "search":
            targets = _matching_cells(grid, ref, locs=locs)
            if not targets and self._partial:
                # Exploring opens a door only when nothing else is left to see: BabyAI's strict
                # levels fail on a door toggled out of turn, and the planner names the door to
                # open when exploring needs one.
                explore = _Search(grid, key_color, GO_TO_DOOR_PENALTY)
                w = grid.width
                if ref.loc is None:
                    return explore.path(state, lambda f: grid.kind[f] == UNSEEN, final=[])
                # "search for the key behind you": only that side of the start is explored
                # (Memory's cue lies behind the start, the answer ahead, next to a trap).
                return explore.path(state, lambda f: grid.kind[f] == UNSEEN and locs.at(ref.loc, (f % w, f // w)), final=[])
            verb = "go_to"  # known already (or full view): looking at it is searching it
        else:
            targets = _matching_cells(grid, ref, verb, locs)
            if verb == "pick_up" and len(targets) > 1:
                targets = _nearest_to_later(grid, targets, ref, plan[1:] if plan else (), locs)
            if verb == "open" and key_color is not None:
                # Holding a key means its locked door is the one to open; a closed door of the same
                # colour nearer by is only on the way.
                locked = {c for c in targets if grid.kind[c] == LOCKED and grid.objs[c].color == key_color}
                targets = locked or targets
        if not targets:
            return None
        final = {
            "go_to": [FORWARD] if ref.type == "goal" else [DONE],
            "pick_up": [PICKUP],
            "open": [TOGGLE],
            "close": [TOGGLE],
        }[verb]
        return self._path_to(grid, key_color, state, targets, final)

    def _path_to(self, grid: _Grid, key_color: str | None, state: tuple[int, int, int], targets: set[int], final: list[int]) -> _Path | None:
        """The cheapest way to face one of `targets`, then `final`."""
        path = _Search(grid, key_color, self._door_penalty).path(state, targets.__contains__, final=final)
        if path is None and self._partial:
            # Seen across an unexplored patch: assume the unseen cells are free, go, and replan as
            # they come into view (a cell is always seen before the agent steps into it).
            path = _Search(grid, key_color, self._door_penalty, through_unseen=True).path(state, targets.__contains__, final=final)
        return path


def _nearest_to_later(grid: _Grid, targets: set[int], ref: ObjectRef, later: Sequence[Subgoal], locs) -> set[int]:
    """Of several objects that fit a pick-up, those nearest the objects of the later subgoals.

    The subgoal language names an object by type and colour only; when the planner moves a
    green ball aside from a door while another green ball lies nearer (ObstructedMaze), the
    one meant is the one next to what the plan goes on to (the door)."""
    w = grid.width
    later_cells = {c for sg in later if (sg.object.type, sg.object.color) != (ref.type, ref.color)
                   for c in _matching_cells(grid, sg.object, locs=locs)}
    if not later_cells:
        return targets

    def dist(c: int) -> int:
        return min(abs(c % w - o % w) + abs(c // w - o // w) for o in later_cells)

    best = min(dist(c) for c in targets)
    return {c for c in targets if dist(c) == best}


def _front_free(env) -> bool:
    """The live cell in front can be walked into (or is a door, which the plan toggles first)."""
    ax, ay = env.agent_pos
    dx, dy = DIR_TO_VEC[env.agent_dir]
    obj = env.grid.get(ax + dx, ay + dy)
    return obj is None or obj.type == "door" or obj.can_overlap()


def _fits(obj, ref: ObjectRef, locs: StartLocations | None) -> bool:
    if obj is None or obj.type != ref.type or (ref.color is not None and obj.color != ref.color):
        return False
    return ref.loc is None or (locs is not None and locs.fits(obj, ref.loc))


def _cells_next_to(grid: _Grid, cells: set[int]) -> set[int]:
    """Bare floor cells 4-adjacent to any of `cells`: where a put_next can drop."""
    return {n for c in cells for n in _neighbours(grid, c) if grid.kind[n] == FREE and grid.objs[n] is None}


def _matching_cells(grid: _Grid, ref: ObjectRef, verb: str = "go_to", locs: StartLocations | None = None) -> set[int]:
    cells = set()
    for i, obj in enumerate(grid.objs):
        if not _fits(obj, ref, locs):
            continue
        if verb == "open" and obj.type == "door" and obj.is_open:
            continue
        if verb == "close" and obj.type == "door" and not obj.is_open:
            continue
        cells.add(i)
    return cells


def _needed_cells(grid: _Grid, later: Sequence[Subgoal], partial: bool, locs: StartLocations | None = None) -> set[int]:
    """Cells that must stay reachable after a drop: the objects of the later subgoals (and, when
    exploring is still to come, the unseen cells)."""
    needed: set[int] = set()
    for sg in later:
        found = _matching_cells(grid, sg.object, locs=locs)
        if sg.target is not None:
            found |= _matching_cells(grid, sg.target, locs=locs)
        needed |= found
        if not found and partial:
            needed |= {i for i, k in enumerate(grid.kind) if k == UNSEEN}
    return needed


@dataclass
class _Search:
    """Dijkstra over (x, y, direction) on one _Grid."""

    grid: _Grid
    key_color: str | None
    door_penalty: int
    through_unseen: bool = False

    def _forward(self, cell: int) -> tuple[int, list[int]] | None:
        k = self.grid.kind[cell]
        if k == FREE:
            return 1, [FORWARD]
        if k == CLOSED:
            return 2 + self.door_penalty, [TOGGLE, FORWARD]
        if k == LOCKED and self.key_color is not None and self.grid.objs[cell].color == self.key_color:
            return 2 + self.door_penalty, [TOGGLE, FORWARD]
        if k == UNSEEN and self.through_unseen:
            return 3, [FORWARD]
        return None

    def _front(self, x: int, y: int, d: int) -> int | None:
        dx, dy = DIR_TO_VEC[d]
        fx, fy = x + dx, y + dy
        if 0 <= fx < self.grid.width and 0 <= fy < self.grid.height:
            return fy * self.grid.width + fx
        return None

    def explore(self, start: tuple[int, int, int]):
        """Yield (cost, state, front cell) in order of cost, with the way to each kept in self.prev."""
        self.prev: dict[tuple[int, int, int], tuple[tuple[int, int, int], list[int]]] = {}
        dist = {start: 0}
        heap = [(0, start)]
        while heap:
            d, s = heapq.heappop(heap)
            if d > dist[s]:
                continue
            x, y, dr = s
            front = self._front(x, y, dr)
            yield d, s, front
            moves: list[tuple[tuple[int, int, int], int, list[int]]] = [
                ((x, y, (dr - 1) % 4), 1, [LEFT]),
                ((x, y, (dr + 1) % 4), 1, [RIGHT]),
            ]
            if front is not None:
                fwd = self._forward(front)
                if fwd is not None:
                    moves.append(((front % self.grid.width, front // self.grid.width, dr), fwd[0], fwd[1]))
            for ns, c, acts in moves:
                nd = d + c
                if nd < dist.get(ns, 1 << 30):
                    dist[ns] = nd
                    self.prev[ns] = (s, acts)
                    heapq.heappush(heap, (nd, ns))

    def _way(self, start: tuple[int, int, int], end: tuple[int, int, int], final: list[int]) -> _Path:
        actions: list[int] = []
        states: list[tuple[int, int, int]] = []
        s = end
        while s != start:
            p, acts = self.prev[s]
            # a toggle leaves the state as it was; the forward after it moves on
            actions[:0] = acts
            states[:0] = [p] * len(acts)
            s = p
        actions += final
        states += [end] * len(final)
        return _Path(actions, states)

    def path(self, start: tuple[int, int, int], is_goal: Callable[[int], bool], final: list[int]) -> _Path | None:
        for _, s, front in self.explore(start):
            if front is not None and is_goal(front):
                return self._way(start, s, final)
        return None

    def drop_path(self, start: tuple[int, int, int], needed: set[int], avoid: set[int] = frozenset()) -> _Path | None:
        """The cheapest state facing a free cell where the carried object blocks nothing needed
        (a cell of `avoid` only when there is no other)."""
        g = self.grid
        region = _region(g, start[1] * g.width + start[0], blocked=None)
        best: tuple[int, tuple[int, int, int]] | None = None
        for cost, s, front in self.explore(start):
            if best is not None and cost >= best[0]:
                break
            if front is None or g.kind[front] != FREE or g.objs[front] is not None:
                continue  # only bare floor: not a door, not the goal, not unseen
            score = cost + self._drop_penalty(s, front, region, needed) + (AVOID_DROP_PENALTY if front in avoid else 0)
            if score < (1 << 20) and (best is None or score < best[0]):
                best = (score, s)
        return self._way(start, best[1], [DROP]) if best is not None else None

    def _drop_penalty(self, s: tuple[int, int, int], front: int, region: set[int], needed: set[int]) -> int:
        g = self.grid
        penalty = 0
        near = _neighbours(g, front)
        if any(g.objs[n] is not None and g.objs[n].type == "door" for n in near):
            penalty += DOOR_NEAR_DROP_PENALTY
        after = _region(g, s[1] * g.width + s[0], blocked=front)
        lost = (region - after) - {front}
        if lost:
            penalty += CUT_OFF_DROP_PENALTY
        reach = after | {n for c in after for n in _neighbours(g, c)}
        if any(c not in reach for c in needed if c in region or any(n in region for n in _neighbours(g, c))):
            return 1 << 20  # something still needed would be walled off
        return penalty


def _neighbours(g: _Grid, cell: int) -> list[int]:
    x, y = cell % g.width, cell // g.width
    out = []
    if x > 0:
        out.append(cell - 1)
    if x < g.width - 1:
        out.append(cell + 1)
    if y > 0:
        out.append(cell - g.width)
    if y < g.height - 1:
        out.append(cell + g.width)
    return out


def _region(g: _Grid, start: int, blocked: int | None) -> set[int]:
    """Cells the agent could walk to, doors of every kind and unseen cells counted as passable."""
    seen = {start}
    stack = [start]
    while stack:
        c = stack.pop()
        for n in _neighbours(g, c):
            if n in seen or n == blocked or g.kind[n] == BLOCKED:
                continue
            seen.add(n)
            stack.append(n)
    return seen


def shortest_first_actions(env, ref: ObjectRef) -> frozenset[int] | None:
    """The actions (of turn left, turn right, forward) that begin a cheapest way, over the whole
    grid, to stand facing an object that fits `ref`: what a policy closing in on that object
    would do now. Closed doors count as walls, so that every way is turns and steps of cost 1.
    None when no such object can be reached that way, or the agent already faces one."""
    grid = _known_grid(env, None)
    grid.kind = [BLOCKED if k in (CLOSED, LOCKED) else k for k in grid.kind]
    targets = _matching_cells(grid, ref)
    if not targets:
        return None
    u = base_env(env)
    x, y, d = int(u.agent_pos[0]), int(u.agent_pos[1]), int(u.agent_dir)
    search = _Search(grid, None, 0)

    def cost(state: tuple[int, int, int]) -> int | None:
        return next((c for c, _, front in search.explore(state) if front is not None and front in targets), None)

    now = cost((x, y, d))
    if not now:  # unreachable (None) or facing one already (0)
        return None
    successors = {LEFT: (x, y, (d - 1) % 4), RIGHT: (x, y, (d + 1) % 4)}
    front = search._front(x, y, d)
    if front is not None and grid.kind[front] == FREE:
        successors[FORWARD] = (front % grid.width, front // grid.width, d)
    return frozenset(a for a, s in successors.items() if cost(s) == now - 1)


# What stepping into a cell costs on the way to an object, for facing_costs: a door is opened
# first (toggle, forward), an object in the way is picked up and put aside (about three actions).
_ENTER_COST = {"door": 2, "key": 3, "ball": 3, "box": 3}
_NO_ENTRY = ("wall", "lava")
_STEPS = [(int(dx), int(dy)) for dx, dy in DIR_TO_VEC]


def facing_costs(env, ref: ObjectRef, verb: str = "go_to") -> dict[tuple[int, int, int], int] | None:
    """For every (x, y, direction) on the whole grid, the fewest actions to stand facing an
    object that fits `ref` (0 when facing one): turns and steps cost 1, stepping into a door 2,
    into a key, ball or box 3 (it has to be moved), walls and lava never. None when no object
    fits. One search backwards from the facing states answers every start at once, so a caller
    can look the agent up after each step until the grid changes."""
    grid = _known_grid(env, None)
    w, h = grid.width, grid.height
    targets = _matching_cells(grid, ref, verb)
    if not targets:
        return None
    enter = [None if obj is not None and obj.type in _NO_ENTRY
             else 1 if obj is None or obj.can_overlap() or (obj.type == "door" and obj.is_open)
             else _ENTER_COST.get(obj.type, 3) for obj in grid.objs]
    cost: dict[tuple[int, int, int], int] = {}
    heap: list[tuple[int, tuple[int, int, int]]] = []
    for i in range(w * h):
        if enter[i] is None:
            continue
        x, y = i % w, i // w
        for d, (dx, dy) in enumerate(_STEPS):
            fx, fy = x + dx, y + dy
            if 0 <= fx < w and 0 <= fy < h and fy * w + fx in targets:
                cost[(x, y, d)] = 0
                heap.append((0, (x, y, d)))
    while heap:
        c, (x, y, d) = heapq.heappop(heap)
        if c > cost[(x, y, d)]:
            continue
        # the states one action before this one: turned the other way, or one step behind it
        before = [((x, y, (d + 1) % 4), 1), ((x, y, (d - 1) % 4), 1)]
        dx, dy = _STEPS[d]
        bx, by = x - dx, y - dy
        if 0 <= bx < w and 0 <= by < h and enter[by * w + bx] is not None:
            before.append(((bx, by, d), enter[y * w + x]))
        for s, step in before:
            if c + step < cost.get(s, 1 << 30):
                cost[s] = c + step
                heapq.heappush(heap, (c + step, s))
    return cost
