"""The rule-based planner: WorldState + history -> the remaining plan, first = the next subgoal.

It works from the WorldState alone (objects and the known grid), so it is the same code for the
privileged `full` view used in training and for the `partial` view an LLM would get. The plan is
built by walking a copy of the grid forward: to reach the target, deal with the first obstacle
on the cheapest way to it (a locked door: fetch its key and open it; a key, ball or box in the
way: pick it up and drop it aside), and repeat until the way is clear. The agent carries one
object at a time, so whatever it holds is dropped before the next pick-up. Under `partial`, an
object not seen yet becomes "search for ..." (the executor explores) followed by what would be
done with it; a closed door that is the only way on to unexplored cells may be opened first.

Missions (lgrl_shared.missions) are phases of tasks. Which tasks are done is read from the
history of completed subgoals (a task is done by the first completed subgoal after the previous
phase that carries it out); the plan is the plan for the first task still to do, followed by
the final subgoal of each task after it. Further rules:
- A door a pending `open` task names that already stands open is closed and opened again:
  BabyAI counts only the toggle that opens it.
- A locked door whose key is nowhere known, with boxes known, gets "open the box" first: keys
  hide in boxes (KeyInBox, ObstructedMaze). A box a task names is never opened.
- On the way to a goal square, closed doors are subgoals of their own ("open the red door"),
  which tells the agent the way through MultiRoom-like mazes; elsewhere the executor opens them,
  unless the option `door_subgoals` is "all": then every closed door on the way is a subgoal
  (KeyCorridor's key lies behind one, and a subgoal pays the agent for finding `toggle` there).
- With the option `approach`, each "pick up X" is preceded by "go to X" unless the agent already
  faces X: the walk to an object is the GoTo stages' skill, and the pick-up one step after it.
- `put_next` picks the object up (after what clears the way to it), then puts it down.

The plan is what the rule set believes remains, so its length is the n of the LGRL reward.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

from lgrl_shared.describe import relative
from lgrl_shared.grammar import subgoal_of
from lgrl_shared.locations import at_location, start_room
from lgrl_shared.missions import ANY_OBJECT_TYPES, Desc, Mission, Task, UnsupportedMission, parse_mission
from lgrl_shared.schemas import ObjectRef, Subgoal, WorldObject, WorldState
from lgrl_planner.navigation import GridModel, Pos, cheapest_way, frontier, reachable

DOOR_SUBGOALS = ("goal", "all")
"""Which missions get the closed doors on their way as subgoals: those to a goal square (the
default, which every committed result used), or all."""


@dataclass(frozen=True)
class RuleOptions:
    """How fine the rule plan is; the defaults are the rules every paper-protocol result used."""

    door_subgoals: str = "goal"
    """one of DOOR_SUBGOALS: closed doors on the way are subgoals on goal missions, or on all."""
    approach: bool = False
    """"go to X" before each "pick up X" that the agent does not face."""

    def __post_init__(self) -> None:
        if self.door_subgoals not in DOOR_SUBGOALS:
            raise ValueError(f"door_subgoals must be one of {', '.join(DOOR_SUBGOALS)}, not {self.door_subgoals!r}")

    def identity(self) -> dict[str, Any]:
        """The options that differ from the defaults (part of the cache key)."""
        return {k: v for k, v in asdict(self).items() if v != getattr(DEFAULT_RULES, k)}


DEFAULT_RULES = RuleOptions()
MAX_DEPTH = 6  # nested obstacles (a key behind a blocked door behind ...): far more than any env here
MAX_REPEATS = 16  # the same subgoal completed this often in one episode means the plan goes round in circles


class NoPlanError(ValueError):
    """The mission is unknown or nothing can be done towards it; `reason` says which."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def rule_plan(world: WorldState, history: Sequence[Subgoal], options: RuleOptions = DEFAULT_RULES) -> list[Subgoal]:
    """The remaining plan for `world`'s mission; raises NoPlanError (UnsupportedMission, a
    NoPlanError too, for a mission it cannot read)."""
    try:
        mission = parse_mission(world.mission)
    except UnsupportedMission as exc:
        raise UnsupportedMissionPlan(exc) from exc
    _check_not_looping(history)
    plan = _Planning.start(world, options.door_subgoals).plan(mission, pending_tasks(mission, history))
    return _with_approaches(plan, world, history) if options.approach else plan


def _with_approaches(plan: list[Subgoal], world: WorldState, history: Sequence[Subgoal]) -> list[Subgoal]:
    """"go to X" before each "pick up X", except a first one whose object the agent faces or
    has just gone to (the approach is done: the pick-up is next)."""
    out: list[Subgoal] = []
    for i, sg in enumerate(plan):
        if sg.verb == "pick_up" and not (out and out[-1].verb == "go_to" and out[-1].object == sg.object):
            if i > 0 or not (_faces(world, sg.object) or (history and history[-1] == subgoal_of("go_to", sg.object))):
                out.append(subgoal_of("go_to", sg.object))
        out.append(sg)
    return out


def _faces(world: WorldState, ref: ObjectRef) -> bool:
    return any(relative(world, tuple(o.pos)) == (1, 0) and _matches(o, ref) for o in world.objects)


class UnsupportedMissionPlan(NoPlanError):
    """rule_plan's NoPlanError for a mission the grammar cannot read; `unsupported` says why."""

    def __init__(self, unsupported: UnsupportedMission) -> None:
        super().__init__(unsupported.reason)
        self.unsupported = unsupported


def pending_tasks(mission: Mission, history: Sequence[Subgoal]) -> list[Task]:
    """The tasks not yet done, in the order they are to be done (current phase first)."""
    start = 0
    for p, phase in enumerate(mission.phases):
        done_at: list[int] = []
        pending: list[Task] = []
        for task in phase:
            at = next((i for i in range(start, len(history)) if task.done_by(history[i])), None)
            if at is None:
                pending.append(task)
            else:
                done_at.append(at)
        if pending:
            later = [t for ph in mission.phases[p + 1 :] for t in ph]
            return pending + later
        start = max(done_at) + 1
    return []


def _check_not_looping(history: Sequence[Subgoal]) -> None:
    counts: dict[str, int] = {}
    for sg in history:
        counts[sg.text] = counts.get(sg.text, 0) + 1
        if counts[sg.text] >= MAX_REPEATS:
            raise NoPlanError(f"{sg.text!r} was completed {counts[sg.text]} times; the plan goes round in circles")


_PICKABLE = ("key", "ball", "box")


def _matches(obj: WorldObject | ObjectRef, ref: ObjectRef | Desc) -> bool:
    type_ok = obj.type in ANY_OBJECT_TYPES if ref.type is None else obj.type == ref.type
    return type_ok and (ref.color is None or obj.color == ref.color)



def _ref(obj: WorldObject | ObjectRef, loc: str | None = None) -> ObjectRef:
    return ObjectRef(type=obj.type, color=obj.color, loc=loc)


def _subgoal(verb: str, obj: WorldObject | ObjectRef, loc: str | None = None) -> Subgoal:
    """The subgoal on `obj`; `loc` keeps a mission's location qualifier in its text."""
    return subgoal_of(verb, _ref(obj, loc))


def _final_subgoal(task: Task) -> Subgoal:
    fallback = "door" if task.verb == "open" else "ball"
    return subgoal_of(task.verb, task.object.concrete(fallback), task.target.concrete() if task.target else None)


@dataclass
class _Planning:
    """One planning pass: a grid that is changed as the plan would change it, and the plan so far."""

    grid: GridModel
    pos: Pos
    carrying: ObjectRef | None
    partial: bool
    world: WorldState
    room: set[Pos] | None  # the room the agent started in (for BabyAI locations)
    steps: list[Subgoal] = field(default_factory=list)
    dropped: list[ObjectRef] = field(default_factory=list)  # put down by this plan, off the grid copy
    door_subgoals: str = "goal"  # one of DOOR_SUBGOALS
    explicit_doors: bool = False  # closed doors on the way are subgoals (for this task)
    to_goal_square: bool = False  # the task goes to a goal square (its balls move: Dynamic-Obstacles)
    keep: list[ObjectRef] = field(default_factory=list)  # descriptions of objects the tasks name
    _opening_way: bool = False  # inside _open_way_to_unseen (it must not call itself)

    @classmethod
    def start(cls, world: WorldState, door_subgoals: str = "goal") -> _Planning:
        return cls(
            door_subgoals=door_subgoals,
            grid=GridModel.from_world(world),
            pos=(int(world.agent.pos[0]), int(world.agent.pos[1])),
            carrying=world.agent.carrying,
            partial=world.observability == "partial",
            world=world,
            room=start_room(world),
        )

    # -- missions ---------------------------------------------------------------------------

    def plan(self, mission: Mission, pending: list[Task]) -> list[Subgoal]:
        """Steps for the first pending task, then the final subgoal of each later one. With
        nothing pending the last task is planned again (GoToDoor's `done` needs it repeated)."""
        self.keep = [t.object for t in mission.tasks] + [t.target for t in mission.tasks if t.target is not None]
        task, later = (pending[0], pending[1:]) if pending else (mission.phases[-1][-1], [])
        if mission.form == "memory":
            cue = self._memory_cue()
            if cue is None:  # not seen yet: it lies behind the start (or beside it, then in view)
                self.steps.append(subgoal_of("search", ObjectRef(type="key", loc="behind")))
                return self.steps + [subgoal_of("go_to", ObjectRef(type="key", loc="front"))]
            task = Task("go_to", Desc(type=cue.type, color=cue.color, loc="front"))
        self.to_goal_square = task.object.type == "goal"
        self.explicit_doors = self.to_goal_square or self.door_subgoals == "all"
        self._task(task)
        return self.steps + [_final_subgoal(t) for t in later]

    def _memory_cue(self) -> WorldObject | None:
        """Memory's cue: a key or ball known that does not lie ahead of the start."""
        if self.world.start is None:
            return None
        for o in self.grid.objects.values():
            if o.type in ("key", "ball") and not at_location(self.world, o.pos, "front", None):
                return o
        return None

    def _task(self, task: Task) -> None:
        target = task.object
        if task.verb == "open":
            self._open_mission(target)
        elif task.verb == "put_next":
            self._put_mission(target, task.target)
        elif task.verb == "pick_up" and self.carrying is not None and self._fits(self.carrying, target):
            self.steps.append(_subgoal("pick_up", self.carrying, target.loc))  # done; the tracker sees it
        else:
            self._reach_mission(task.verb, target)

    def _reach_mission(self, verb: str, target: Desc) -> None:
        obj = self._locate(target, pickable=verb == "pick_up")
        if obj is None:
            self._search_for(target.concrete(), unlock_first=True)
            if verb == "pick_up":
                self._hands_free()
            self.steps.append(subgoal_of(verb, target.concrete()))
            return
        self._clear_way(obj)
        if verb == "pick_up":
            self._hands_free()
        self.steps.append(_subgoal(verb, obj, target.loc))

    def _put_mission(self, moved: Desc, fixed: Desc) -> None:
        fixed_obj = self._locate(fixed) if self._known(fixed) else None
        if fixed_obj is not None:
            way = cheapest_way(self.grid, self.pos, _pos(fixed_obj))
            if way is not None and way.obstacles:
                # Clear the way to where it goes first: that may need the hands (and puts down
                # what they hold, to be picked up again below).
                self._clear_way(fixed_obj)
        put_down = next((r for r in self.dropped if self._fits(r, moved)), None)
        if self.carrying is not None and self._fits(self.carrying, moved):
            held = self.carrying
        elif put_down is not None:
            self.dropped.remove(put_down)
            self._hands_free()
            self.steps.append(subgoal_of("pick_up", put_down))
            held = put_down
        else:
            obj = self._locate(moved, pickable=True)
            if obj is None:
                self._search_for(moved.concrete(), unlock_first=True)
                self._hands_free()
                held = moved.concrete()
                self.steps.append(subgoal_of("pick_up", held))
            else:
                self._fetch(obj, 0)
                held = _ref(obj, moved.loc)
        self.carrying = held
        known = self._known(fixed)
        if not known and self.partial:
            self.steps.append(subgoal_of("search", fixed.concrete()))
        # A fixed object given as "a door" or "the object" is named by the one the plan would
        # use when its colour is known; otherwise the description stands.
        named = _ref(known[0], fixed.loc) if fixed.type is None and known else fixed.concrete("ball")
        self.steps.append(subgoal_of("put_next", _ref(held, moved.loc), named))

    def _open_mission(self, target: Desc) -> None:
        known = self._known(target)
        doors = [o for o in known if o.state != "open"]
        door = self._cheapest(doors)
        if door is None and known:
            # Already open but the task is not done: BabyAI counts only a toggle that opens it.
            door = self._cheapest(known)
            if door is not None:
                self._clear_way(door)
                self.steps.append(_subgoal("close", door, target.loc))
                self.steps.append(_subgoal("open", door, target.loc))
                return
        if door is None:
            self._search_for(target.concrete("door"), unlock_first=False)
            self.steps.append(subgoal_of("open", target.concrete("door")))
            return
        self._clear_way(door)
        self._open(door, loc=target.loc)

    # -- building blocks --------------------------------------------------------------------

    def _fits(self, obj: WorldObject | ObjectRef, ref: ObjectRef | Desc) -> bool:
        """`obj` fits the description `ref`, its BabyAI location included."""
        if not _matches(obj, ref):
            return False
        if ref.loc is None:
            return True
        if isinstance(obj, ObjectRef):  # carried: the description was resolved when it was picked up
            return obj.loc == ref.loc or obj.loc is None
        return at_location(self.world, obj.pos, ref.loc, self.room)

    def _known(self, ref: ObjectRef | Desc, pickable: bool = False) -> list[WorldObject]:
        return [o for o in self.grid.objects.values() if self._fits(o, ref) and (not pickable or o.type in _PICKABLE)]

    def _cheapest(self, objs: list[WorldObject]) -> WorldObject | None:
        best: tuple[int, WorldObject] | None = None
        for obj in objs:
            way = cheapest_way(self.grid, self.pos, _pos(obj))
            if way is not None and (best is None or way.cost < best[0]):
                best = (way.cost, obj)
        return best[1] if best else None

    def _locate(self, ref: ObjectRef | Desc, pickable: bool = False) -> WorldObject | None:
        found = self._known(ref, pickable)
        if not found:
            return None
        obj = self._cheapest(found)
        if obj is None:
            raise NoPlanError(f"every {ref.color or ''} {ref.type} known is walled off".replace("  ", " "))
        return obj

    def _clear_way(self, target: WorldObject, depth: int = 0) -> None:
        """Subgoals that make `target` approachable; moves the simulated agent next to it."""
        if depth > MAX_DEPTH:
            raise NoPlanError(f"too many obstacles nested in front of the {target.color or ''} {target.type}")
        for _ in range(4 * MAX_DEPTH):
            way = cheapest_way(self.grid, self.pos, _pos(target))
            if way is None:
                raise NoPlanError(f"the {target.color or ''} {target.type} at {list(target.pos)} cannot be reached")
            closed = self._door_subgoal_on(way.cells)
            if not way.obstacles and closed is None:
                if way.cells:
                    self.pos = way.cells[-1]
                return
            if closed is not None and (not way.obstacles or way.cells.index(closed) < way.cells.index(way.obstacles[0])):
                door = self.grid.objects[closed]
                self._clear_way(door, depth + 1)
                self._open(door, depth + 1)
                continue
            blocker = self.grid.objects[way.obstacles[0]]
            if self.to_goal_square and blocker.type == "ball":
                # A ball on the way to a goal square is a moving obstacle (Dynamic-Obstacles, whose
                # agent cannot even pick up): the executor waits for it to move on.
                self.pos = way.cells[-1] if way.cells else self.pos
                return
            if blocker.type == "door":
                self._clear_way(blocker, depth + 1)
                self._open(blocker, depth + 1)
            else:
                self._move_aside(blocker, depth + 1)
        raise NoPlanError(f"the way to the {target.color or ''} {target.type} does not clear")

    def _door_subgoal_on(self, cells: list[Pos]) -> Pos | None:
        """The first closed door on `cells` that is a subgoal of its own, if any. Beyond goal
        missions, only a door whose colour no other known door has: "open the yellow door" in
        front of a locked yellow one would send the agent to either."""
        if not self.explicit_doors:
            return None
        closed = self._closed_door_on(cells)
        if closed is None or self.to_goal_square:
            return closed
        colour = self.grid.objects[closed].color
        same = [o for o in self.grid.objects.values() if o.type == "door" and o.color == colour]
        return closed if len(same) == 1 else None

    def _closed_door_on(self, cells: list[Pos]) -> Pos | None:
        for c in cells:
            obj = self.grid.objects.get(c)
            if obj is not None and obj.type == "door" and obj.state == "closed":
                return c
        return None

    def _open(self, door: WorldObject, depth: int = 0, loc: str | None = None) -> None:
        """Open a door the agent stands next to (fetching its key first if it is locked)."""
        if door.state == "locked" and not (self.carrying == ObjectRef(type="key", color=door.color)):
            key_ref = ObjectRef(type="key", color=door.color)
            key = self._locate(key_ref)
            if key is None and key_ref not in self.dropped:
                key = self._key_from_box(key_ref, depth)
            if key is None and key_ref in self.dropped:
                # Put down earlier in this plan to free the hands (lies where it blocks nothing).
                self.dropped.remove(key_ref)
                self._hands_free()
                self.steps.append(_subgoal("pick_up", key_ref))
                self.carrying = key_ref
            elif key is None:
                self._search_for(key_ref, unlock_first=False)
                self._hands_free()
                self.steps.append(_subgoal("pick_up", key_ref))
                self.carrying = key_ref
            else:
                self._fetch(key, depth + 1)
            self._clear_way(door, depth + 1)
        self.steps.append(_subgoal("open", door, loc))
        self.grid.open_door(_pos(door))

    def _key_from_box(self, key_ref: ObjectRef, depth: int) -> WorldObject | None:
        """A key that is nowhere known may hide in a box: open the cheapest box no task names, and
        plan as if the key lay where the box stood. Under partial the reachable world is explored
        first (the key may simply not be seen yet). None if there is no such box."""
        if self.partial and frontier(self.grid, reachable(self.grid, self.pos)):
            return None
        boxes = [o for o in self.grid.objects.values() if o.type == "box" and not self._kept(o)]
        box = self._cheapest(boxes)
        if box is None:
            return None
        self._clear_way(box, depth + 1)
        return self._open_box(box, key_ref.color)

    def _fetch(self, obj: WorldObject, depth: int) -> None:
        self._clear_way(obj, depth)
        self._hands_free()
        self.steps.append(_subgoal("pick_up", obj))
        self.grid.remove_object(_pos(obj))
        self.carrying = _ref(obj)

    def _move_aside(self, obj: WorldObject, depth: int) -> None:
        # Picked up and held until the hands are needed: then it is dropped where it blocks
        # nothing (the executor picks the cell), so on the planning grid it is simply gone. Held,
        # not dropped at once, because it may be just what is needed next (DoorKey's key lies in
        # front of its door). A box in the way while a locked door's key is missing is opened
        # instead: it may hold that key (KeyInBox puts it in front of the door).
        missing = self._missing_key_colors()
        if obj.type == "box" and missing and not self._kept(obj):
            self._clear_way(obj, depth)
            self._open_box(obj, missing[0])
            return
        self._fetch(obj, depth)

    def _kept(self, obj: WorldObject) -> bool:
        return any(_matches(obj, k) for k in self.keep)

    def _missing_key_colors(self) -> list[str]:
        """Colours of locked doors whose key is neither known, carried nor dropped by this plan."""
        out = []
        for o in self.grid.objects.values():
            if o.type != "door" or o.state != "locked" or o.color in out:
                continue
            ref = ObjectRef(type="key", color=o.color)
            if self.carrying == ref or ref in self.dropped or self._known(ref):
                continue
            out.append(o.color)
        return out

    def _open_box(self, box: WorldObject, key_color: str) -> WorldObject:
        """`open the box` (the agent stands next to it); the plan goes on as if the key of
        `key_color` lay where the box stood (the planner is asked again once the box is open)."""
        self.steps.append(_subgoal("open", box))
        key = WorldObject(type="key", color=key_color, pos=box.pos)
        pos = _pos(box)
        self.grid.objects[pos] = key
        self.grid.codes[pos[1]][pos[0]] = "K"
        self.grid._recost(pos)
        return key

    def _hands_free(self) -> None:
        if self.carrying is not None:
            self.steps.append(_subgoal("drop", self.carrying))
            self.dropped.append(self.carrying)
            self.carrying = None

    def _search_for(self, ref: ObjectRef, *, unlock_first: bool) -> None:
        """`ref` is not known: explore for it (partial) or give up (full: it is not there)."""
        if not self.partial:
            raise NoPlanError(f"there is no {_phrase(ref)} in the world")
        region = reachable(self.grid, self.pos)
        if unlock_first:
            # A locked door hides part of the world; the target is most likely behind it (as in
            # KeyCorridor and UnlockPickup), so the door is opened before exploring elsewhere.
            locked = [o for o in self.grid.objects.values() if o.type == "door" and o.state == "locked"]
            # A door whose key is at hand (known, carried, put down) first: UnlockToUnlock hides
            # the second door's key behind the first door.
            missing = set(self._missing_key_colors())
            door = self._cheapest([o for o in locked if o.color not in missing]) or self._cheapest(locked)
            if door is not None and self._leads_to_unseen(door):
                self._clear_way(door)
                self._open(door)
                self.steps.append(subgoal_of("search", ref))
                return
        if not frontier(self.grid, region):
            if not self._open_way_to_unseen():
                raise NoPlanError(f"no {_phrase(ref)} is known and nothing reachable is left to explore")
            self.steps.append(subgoal_of("search", ref))
            return

        door = self._exploration_door()
        if door is not None:
            self._clear_way(door)
            self.steps.append(_subgoal("open", door))
            self.grid.open_door(_pos(door))
        self.steps.append(subgoal_of("search", ref))

    def _open_way_to_unseen(self) -> bool:
        """Nothing is left to explore without dealing with an obstacle: clear the cheapest way to
        the nearest unseen cell (unlock a door, move an object aside). False if there is none, or
        when clearing it would need this very search again (a key behind the door it locks)."""
        if self._opening_way:
            return False
        unseen = [(x, y) for y, row in enumerate(self.grid.codes) for x, c in enumerate(row) if c == "?"]
        unseen.sort(key=lambda c: abs(c[0] - self.pos[0]) + abs(c[1] - self.pos[1]))
        for cell in unseen[:8]:
            way = cheapest_way(self.grid, self.pos, cell)
            if way is None or not way.obstacles:
                continue
            self._opening_way = True
            try:
                self._clear_way(WorldObject(type="wall", pos=cell))
            except NoPlanError:
                return False
            finally:
                self._opening_way = False
            return True
        return False

    def _leads_to_unseen(self, door: WorldObject) -> bool:
        return any(self.grid.code(n) == "?" for n in self.grid.neighbours(_pos(door)))

    def _exploration_door(self) -> WorldObject | None:
        """The closed door to open when exploring can go on only through closed doors.

        Named only when its colour is unique among the known doors, so "open the grey door" means
        one door for the executor and for the completion check alike.
        """
        open_region = {p for p in reachable(self.grid, self.pos) if not self._is_closed_door(p)}
        walk = _walkable_region(self.grid, self.pos)
        if frontier(self.grid, walk):
            return None  # somewhere to explore without opening anything
        doors = [
            self.grid.objects[p]
            for p in sorted(open_region | set(self.grid.objects))
            if self._is_closed_door(p) and self._leads_to_unseen(self.grid.objects[p])
        ]
        best = self._cheapest(doors)
        if best is None:
            return None
        same_colour = [o for o in self.grid.objects.values() if o.type == "door" and o.color == best.color]
        return best if len(same_colour) == 1 else None

    def _is_closed_door(self, pos: Pos) -> bool:
        obj = self.grid.objects.get(pos)
        return obj is not None and obj.type == "door" and obj.state == "closed"


def _walkable_region(grid: GridModel, start: Pos) -> set[Pos]:
    """Known cells reachable without opening anything (open doors are walked through)."""
    seen = {start}
    stack = [start]
    while stack:
        pos = stack.pop()
        for n in grid.neighbours(pos):
            if n in seen:
                continue
            code = grid.code(n)
            obj = grid.objects.get(n)
            if code in (".", "G") or (code == "D" and obj is not None and obj.state == "open"):
                seen.add(n)
                stack.append(n)
    return seen


def _pos(obj: WorldObject) -> Pos:
    return (int(obj.pos[0]), int(obj.pos[1]))


def _phrase(ref: ObjectRef) -> str:
    return f"{ref.color} {ref.type}" if ref.color else ref.type


def backend_identity(options: RuleOptions = DEFAULT_RULES) -> dict[str, Any]:
    """What identifies this backend's answers (for the planner service's cache key). The default
    rules' identity is what it was before the options, so their cached answers stay valid."""
    return {"backend": "rule", "version": 2, **options.identity()}
