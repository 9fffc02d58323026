"""The subgoal grammar: canonical text of every subgoal, and the missions the planners understand.

Canonical forms (the only text the policy is trained on):
    go_to   -> "go to the {colour} {type}"
    pick_up -> "pick up the {colour} {type}"
    drop    -> "drop the {colour} {type}"
    open    -> "open the {colour} {type}"
    close   -> "close the {colour} {type}"
    search  -> "search for the {colour} {type}"
The colour is left out for types that have none (goal, lava, wall), or when it is unknown.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

from lgrl_shared.schemas import COLORS, OBJECT_TYPES, ObjectRef, Subgoal

VERB_PHRASES: dict[str, str] = {
    "go_to": "go to",
    "pick_up": "pick up",
    "drop": "drop",
    "open": "open",
    "close": "close",
    "search": "search for",
}


class SubgoalParseError(ValueError):
    """A text that is not a subgoal, or one that does not fit the world; `reason` says why."""

    def __init__(self, text: str, reason: str) -> None:
        super().__init__(f"cannot use subgoal {text!r}: {reason}")
        self.text = text
        self.reason = reason


def object_phrase(obj: ObjectRef) -> str:
    return f"the {obj.color} {obj.type}" if obj.color else f"the {obj.type}"


def canonical_text(verb: str, obj: ObjectRef) -> str:
    if verb not in VERB_PHRASES:
        raise SubgoalParseError(verb, f"unknown verb; use one of {', '.join(VERB_PHRASES)}")
    return f"{VERB_PHRASES[verb]} {object_phrase(obj)}"


def make_subgoal(verb: str, obj_type: str, color: str | None = None) -> Subgoal:
    """A Subgoal with its canonical text."""
    obj = ObjectRef(type=obj_type, color=color)
    return Subgoal(verb=verb, object=obj, text=canonical_text(verb, obj))


MissionKind = Literal["go_to", "pick_up", "open", "door_key"]


@dataclass(frozen=True)
class Mission:
    """What an episode asks for. `door_key` is DoorKey's "use the key to open the door and then
    get to the goal": target is the goal, reached through the locked door."""

    kind: MissionKind
    target: ObjectRef


_COLOR_RE = "|".join(COLORS)
_TYPE_RE = "|".join(t for t in OBJECT_TYPES if t != "wall")
_MISSION_RES: list[tuple[MissionKind, re.Pattern[str]]] = [
    ("go_to", re.compile(rf"^go to (?:the|a) (?:(?P<color>{_COLOR_RE}) )?(?P<type>{_TYPE_RE})$")),
    ("pick_up", re.compile(rf"^pick up (?:the|a) (?:(?P<color>{_COLOR_RE}) )?(?P<type>{_TYPE_RE})$")),
    ("open", re.compile(rf"^open (?:the|a) (?:(?P<color>{_COLOR_RE}) )?(?P<type>door)$")),
    ("door_key", re.compile(r"^use the key to open the door and then get to the goal$")),
]


def parse_mission(text: str) -> Mission:
    """The Mission of a Minigrid/BabyAI mission string; SubgoalParseError if it is not one we plan for."""
    norm = " ".join(text.lower().strip().rstrip(".").split())
    for kind, pattern in _MISSION_RES:
        m = pattern.match(norm)
        if m is None:
            continue
        if kind == "door_key":
            return Mission(kind=kind, target=ObjectRef(type="goal"))
        obj_type = m.group("type")
        color = m.group("color") if obj_type in ("key", "ball", "box", "door") else None
        return Mission(kind=kind, target=ObjectRef(type=obj_type, color=color))
    raise SubgoalParseError(
        text,
        "unknown mission; planned forms are 'go to the [colour] TYPE', 'pick up the [colour] TYPE', "
        "'open the [colour] door' and 'use the key to open the door and then get to the goal'",
    )
