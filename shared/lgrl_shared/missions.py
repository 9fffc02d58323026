"""The mission language: what a Minigrid or BabyAI mission string asks for, read from the text alone.

A Mission is a list of phases done in order; the tasks of one phase may be done in any order.
Each task is one of BabyAI's four actions on an object description (type, colour or any colour,
and BabyAI's location qualifier):

    go_to     "go to the red door"          the object is in front of the agent (a goal: stood on)
    pick_up   "pick up a ball on your left"
    open      "open the door behind you"
    put_next  "put the red ball next to a blue key"

Forms read (after lower-casing and collapsing spaces; a final full stop is ignored):
    BabyAI    ACTION; "A and B" (one phase); "A, then B" and "B after you A" (two phases), where
              A and B are one action or several joined by "and". Objects are "the|a [colour]
              TYPE [in front of you | behind you | on your left | on your right]".
    Minigrid  goal squares ("get to the green goal square", "reach the goal", "traverse the
              rooms|maze to get to the goal", with "avoid the lava and" / "find the opening and"
              before it); DoorKey's "use the key to open the door and then get to the goal";
              LockedRoom's "get the C key from the C room, unlock the C door and go to the goal";
              RedBlueDoors' "open the C door then the C door"; Fetch's "[go] get / [go] fetch /
              you must fetch a C TYPE"; PutNear's "put the C TYPE near the C TYPE"; Memory's "go
              to the matching object at the end of the hallway" (the object like the cue seen at
              the start, ahead of the start: the planner names it once it has seen the cue).

Anything else raises UnsupportedMission, whose reason names these forms (KNOWN_FORMS): the planner
answers it with HTTP 422 `unsupported_mission`, and the trainer refuses the env up front.
Playground has no mission at all: it is refused with its own reason.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

from lgrl_shared.schemas import COLORS, LOCATIONS, ObjectRef, Subgoal

TaskVerb = Literal["go_to", "pick_up", "open", "put_next"]

KNOWN_FORMS: tuple[str, ...] = (
    "go to | pick up | open the|a [COLOUR] TYPE [in front of you | behind you | on your left | on your right]",
    "put the|a [COLOUR] TYPE next to the|a [COLOUR] TYPE",
    "ACTION and ACTION / ACTION, then ACTION / ACTION after you ACTION",
    "get to the green goal square / reach the goal / traverse the rooms|maze to get to the goal "
    "(after 'avoid the lava and' or 'find the opening and')",
    "use the key to open the door and then get to the goal",
    "get the COLOUR key from the COLOUR room, unlock the COLOUR door and go to the goal",
    "open the COLOUR door then the COLOUR door",
    "[go] get | [go] fetch | you must fetch a COLOUR TYPE",
    "put the COLOUR TYPE near the COLOUR TYPE",
    "go to the matching object at the end of the hallway",
)
"""The mission forms the planners understand, as quoted in a refusal."""


class UnsupportedMission(ValueError):
    """A mission string no planner here can read; `reason` says why, `forms` what it can read."""

    def __init__(self, mission: str, reason: str) -> None:
        super().__init__(f"unsupported mission {mission!r}: {reason}")
        self.mission = mission
        self.reason = reason
        self.forms = KNOWN_FORMS


def unsupported_detail(exc: UnsupportedMission) -> dict[str, object]:
    """The `detail` of a 422 unsupported_mission answer: the mission, why, and the forms known."""
    return {"mission": exc.mission, "reason": exc.reason, "known_forms": list(exc.forms)}


@dataclass(frozen=True)
class Desc:
    """An object description of a mission: BabyAI's ObjDesc. A type of None is BabyAI's "object"
    (any key, ball, box or door), a colour of None any colour; `loc` as in ObjectRef."""

    type: str | None
    color: str | None = None
    loc: str | None = None

    def concrete(self, fallback: str = "ball") -> ObjectRef:
        """An ObjectRef for a subgoal; "object" becomes `fallback` (a search then looks for that
        type first: any object that fits is as good, and the planner is asked again on the way)."""
        return ObjectRef(type=self.type or fallback, color=self.color, loc=self.loc)


@dataclass(frozen=True)
class Task:
    """One action of a mission on an object description (a colour of None means any colour)."""

    verb: TaskVerb
    object: Desc
    target: Desc | None = None  # put_next: what the object goes next to

    def done_by(self, subgoal: Subgoal) -> bool:
        """Whether completing `subgoal` carries out this task (the planner reads history with it)."""
        if subgoal.verb != self.verb or not describes(self.object, subgoal.object):
            return False
        return self.target is None or (subgoal.target is not None and describes(self.target, subgoal.target))


@dataclass(frozen=True)
class Mission:
    """What an episode asks for: `phases` in order, the tasks of a phase in any order."""

    phases: tuple[tuple[Task, ...], ...]
    form: str  # "babyai", "goal", "door_key", "locked_room", "doors_in_order", "fetch", "put_near"

    @property
    def tasks(self) -> tuple[Task, ...]:
        return tuple(t for phase in self.phases for t in phase)

    @property
    def kind(self) -> str:
        """The last task's verb ("door_key" for DoorKey's mission): what the episode ends on."""
        return "door_key" if self.form == "door_key" else self.phases[-1][-1].verb

    @property
    def target(self) -> ObjectRef | Desc:
        """The last task's object, as an ObjectRef where its type is known (BabyAI's "object"
        stays a Desc)."""
        desc = self.phases[-1][-1].object
        return desc if desc.type is None else desc.concrete()

    @property
    def reaches_goal(self) -> bool:
        return self.target.type == "goal"


ANY_OBJECT_TYPES = ("key", "ball", "box", "door")


def describes(desc: Desc, obj: ObjectRef) -> bool:
    """`obj` fits the description `desc` (same type, colour unless `desc` leaves it open, same location)."""
    type_ok = obj.type in ANY_OBJECT_TYPES if desc.type is None else obj.type == desc.type
    return type_ok and (desc.color is None or obj.color == desc.color) and obj.loc == desc.loc


_C = "|".join(COLORS)
_T = "key|ball|box|door|object"
_LOC_PHRASES = {"in front of you": "front", "behind you": "behind", "on your left": "left", "on your right": "right"}
_LOC = "|".join(_LOC_PHRASES)
_DESC_RE = re.compile(rf"^(?:the|a) (?:(?P<color>{_C}) )?(?P<type>{_T})(?: (?P<loc>{_LOC}))?$")
_GOAL_RE = re.compile(
    r"^(?:(?:avoid the lava|find the opening) and )?"
    r"(?:get to|reach|go to|traverse the (?:rooms|maze) to get to) the (?:green )?goal(?: square)?$"
)
_FIXED: list[tuple[str, re.Pattern[str]]] = [
    ("door_key", re.compile(r"^use the key to open the door and then get to the goal$")),
    ("locked_room", re.compile(
        rf"^get the (?P<key>{_C}) key from the (?:{_C}) room, unlock the (?P<door>{_C}) door and go to the goal$")),
    ("doors_in_order", re.compile(rf"^open the (?P<first>{_C}) door then the (?P<second>{_C}) door$")),
    ("fetch", re.compile(rf"^(?:go get|get|go fetch|fetch|you must fetch) (?:a|the) (?P<color>{_C}) (?P<type>key|ball)$")),
    ("put_near", re.compile(
        rf"^put the (?P<c1>{_C}) (?P<t1>key|ball|box) near the (?P<c2>{_C}) (?P<t2>key|ball|box)$")),
]
_MEMORY_RE = re.compile(r"^go to the matching object at the end of the hallway$")
_REFUSED: list[tuple[re.Pattern[str], str]] = []


def normalize(text: str) -> str:
    return " ".join(text.lower().strip().rstrip(".").split())


def _goal() -> tuple[tuple[Task, ...], ...]:
    return ((Task("go_to", Desc(type="goal")),),)


def _fixed(form: str, m: re.Match[str]) -> tuple[tuple[Task, ...], ...]:
    if form == "door_key":
        return _goal()
    if form == "locked_room":
        key, door = m.group("key"), m.group("door")
        return (
            (Task("pick_up", Desc(type="key", color=key)),),
            (Task("open", Desc(type="door", color=door)),),
            (Task("go_to", Desc(type="goal")),),
        )
    if form == "doors_in_order":
        return tuple((Task("open", Desc(type="door", color=m.group(k))),) for k in ("first", "second"))
    if form == "fetch":
        return ((Task("pick_up", Desc(type=m.group("type"), color=m.group("color"))),),)
    obj = Desc(type=m.group("t1"), color=m.group("c1"))
    return ((Task("put_next", obj, Desc(type=m.group("t2"), color=m.group("c2"))),),)


def _desc(text: str) -> Desc | None:
    m = _DESC_RE.match(text)
    if m is None:
        return None
    loc = _LOC_PHRASES[m.group("loc")] if m.group("loc") else None
    obj_type = None if m.group("type") == "object" else m.group("type")
    return Desc(type=obj_type, color=m.group("color"), loc=loc)


def _action(text: str, mission: str) -> Task:
    for prefix, verb in (("go to ", "go_to"), ("pick up ", "pick_up"), ("open ", "open")):
        if text.startswith(prefix):
            obj = _desc(text[len(prefix):])
            if obj is None:
                break
            if (verb == "open" and obj.type not in ("door", None)) or (verb == "pick_up" and obj.type == "door"):
                raise UnsupportedMission(mission, f"{text!r}: only doors are opened, and doors are not picked up")
            return Task(verb, obj)
    if text.startswith("put ") and " next to " in text:
        moved, _, fixed = text[4:].partition(" next to ")
        a, b = _desc(moved), _desc(fixed)
        if a is not None and b is not None and a.type != "door":
            return Task("put_next", a, b)
    raise UnsupportedMission(mission, f"unknown mission: {text!r} is not an action I know; known forms: " + "; ".join(KNOWN_FORMS))


def _phase(text: str, mission: str) -> tuple[Task, ...]:
    return tuple(_action(part, mission) for part in text.split(" and "))


def _babyai(norm: str, mission: str) -> tuple[tuple[Task, ...], ...]:
    if ", then " in norm:
        first, _, second = norm.partition(", then ")
        return (_phase(first, mission), _phase(second, mission))
    if " after you " in norm:
        later, _, first = norm.partition(" after you ")
        return (_phase(first, mission), _phase(later, mission))
    return (_phase(norm, mission),)


@lru_cache(maxsize=4096)
def parse_mission(text: str) -> Mission:
    """The Mission of a mission string; UnsupportedMission if no planner here can read it."""
    norm = normalize(text)
    if not norm:
        raise UnsupportedMission(text, "the mission is empty (Minigrid's Playground has none): nothing to plan for")
    for pattern, reason in _REFUSED:
        if pattern.match(norm):
            raise UnsupportedMission(text, reason)
    if _GOAL_RE.match(norm):
        return Mission(phases=_goal(), form="goal")
    if _MEMORY_RE.match(norm):
        # Memory: the object like the one seen at the start (the cue, behind or beside the
        # start), ahead at the end of the hallway. The planner names it once the cue is seen.
        return Mission(phases=((Task("go_to", Desc(type=None, loc="front")),),), form="memory")
    for form, pattern in _FIXED:
        m = pattern.match(norm)
        if m is not None:
            return Mission(phases=_fixed(form, m), form=form)
    return Mission(phases=_babyai(norm, text), form="babyai")


def uses_start_pose(mission: str) -> bool:
    """Whether planning `mission` needs the agent's starting pose (a location, or Memory's cue)."""
    try:
        parsed = parse_mission(mission)
    except UnsupportedMission:
        return False
    return parsed.form == "memory" or any(
        t.object.loc is not None or (t.target is not None and t.target.loc is not None) for t in parsed.tasks
    )


def location_phrase(loc: str | None) -> str:
    """" in front of you" for "front", ... ; "" for None."""
    if loc is None:
        return ""
    if loc not in LOCATIONS:
        raise ValueError(f"unknown location {loc!r}; use one of {', '.join(LOCATIONS)}")
    return " " + next(p for p, l in _LOC_PHRASES.items() if l == loc)
