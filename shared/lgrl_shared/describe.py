"""EnvDescription: a WorldState as a short, deterministic English text for a planner's prompt.

Positions are egocentric, as the agent itself sees the world: "2 ahead, 3 left" is two steps
in the direction the agent faces and three to its left (the cell "1 ahead" is the one in front,
where go_to is complete). Absolute coordinates of the agent are given once, so a planner can
also reason on the map.

Example (MiniGrid-UnlockPickup-v0, seed 0, full):
    You are at (3, 3) facing north, carrying nothing. Positions are steps ahead/behind and
    left/right of you. Key: green 1 right. Door: green (locked) 1 behind, 2 right. Box: purple
    2 ahead, 5 right. Locked door: green. The whole 11x6 grid is known.

Objects are grouped by type (groups ordered by their nearest member), nearest first within a
group, at most MAX_LISTED of them; the rest are counted ("and 2 more doors"). Walls are never
listed; lava is summarised as a count and the nearest cell.
"""

from __future__ import annotations

from dataclasses import dataclass

from lgrl_shared.grammar import object_phrase
from lgrl_shared.schemas import WorldObject, WorldState

MAX_LISTED = 10
"""Objects listed by name; the rest are counted, which keeps the text under ~120 words."""

_DIR_VEC: dict[str, tuple[int, int]] = {"east": (1, 0), "south": (0, 1), "west": (-1, 0), "north": (0, -1)}
_PLURAL = {"key": "keys", "ball": "balls", "box": "boxes", "door": "doors", "goal": "goals"}
_TYPE_ORDER = ("key", "ball", "box", "door", "goal")


@dataclass(frozen=True)
class _Placed:
    obj: WorldObject
    ahead: int
    right: int

    @property
    def distance(self) -> int:
        return abs(self.ahead) + abs(self.right)

    @property
    def sort_key(self) -> tuple:
        return (self.distance, _TYPE_ORDER.index(self.obj.type), self.obj.color or "", self.obj.pos)


def relative(world: WorldState, pos: tuple[int, int]) -> tuple[int, int]:
    """(ahead, right) steps from the agent to `pos`; negative means behind / left."""
    fx, fy = _DIR_VEC[world.agent.dir]
    rx, ry = -fy, fx  # facing east (1, 0), the right hand points south (0, 1)
    dx, dy = pos[0] - world.agent.pos[0], pos[1] - world.agent.pos[1]
    return dx * fx + dy * fy, dx * rx + dy * ry


def relative_phrase(ahead: int, right: int) -> str:
    """ "2 ahead, 3 left", "1 behind"; "where you stand" for the agent's own cell (an open door)."""
    parts = []
    if ahead:
        parts.append(f"{abs(ahead)} {'ahead' if ahead > 0 else 'behind'}")
    if right:
        parts.append(f"{abs(right)} {'right' if right > 0 else 'left'}")
    return ", ".join(parts) if parts else "where you stand"


def _entry(p: _Placed) -> str:
    where = relative_phrase(p.ahead, p.right)
    if p.obj.type == "door":
        return f"{p.obj.color} ({p.obj.state}) {where}"
    return f"{p.obj.color} {where}" if p.obj.color else where


def _objects_sentences(placed: list[_Placed]) -> list[str]:
    listed = placed[:MAX_LISTED]
    groups: dict[str, list[_Placed]] = {}
    for p in listed:  # dict order = order of each group's nearest member
        groups.setdefault(p.obj.type, []).append(p)
    sentences = []
    for obj_type, members in groups.items():
        head = (_PLURAL[obj_type] if len(members) > 1 else obj_type).capitalize()
        sentences.append(f"{head}: {'; '.join(_entry(p) for p in members)}.")
    rest = placed[MAX_LISTED:]
    if rest:
        counts: dict[str, int] = {}
        for p in rest:
            counts[p.obj.type] = counts.get(p.obj.type, 0) + 1
        more = ", ".join(f"{n} {_PLURAL[t] if n > 1 else t}" for t, n in counts.items())
        sentences.append(f"And {more} farther away.")
    return sentences


def describe(world: WorldState) -> str:
    """The EnvDescription of `world`: agent, carried object, known objects, locked doors, coverage."""
    agent = world.agent
    carrying = object_phrase(agent.carrying) if agent.carrying else "nothing"
    out = [
        f"You are at ({agent.pos[0]}, {agent.pos[1]}) facing {agent.dir}, carrying {carrying}.",
        "Positions are steps ahead/behind and left/right of you.",
    ]
    placed = sorted(
        (_Placed(o, *relative(world, o.pos)) for o in world.objects if o.type in _TYPE_ORDER),
        key=lambda p: p.sort_key,
    )
    if placed:
        out.extend(_objects_sentences(placed))
    else:
        out.append("No objects seen yet." if world.observability == "partial" else "There are no objects.")
    lava = sorted(
        (_Placed(o, *relative(world, o.pos)) for o in world.objects if o.type == "lava"),
        key=lambda p: (p.distance, p.obj.pos),
    )
    if lava:
        cells = "cell" if len(lava) == 1 else "cells"
        out.append(f"Lava: {len(lava)} {cells}, nearest {relative_phrase(lava[0].ahead, lava[0].right)}.")
    locked = sorted({o.color for o in world.objects if o.type == "door" and o.state == "locked"})
    if locked:
        out.append(f"Locked {'door' if len(locked) == 1 else 'doors'}: {', '.join(locked)}.")
    out.append(_coverage(world))
    return " ".join(out)


def _coverage(world: WorldState) -> str:
    size = f"{world.width}x{world.height}"
    if world.observability == "full":
        return f"The whole {size} grid is known."
    if world.cells is None:
        return f"Only part of the {size} grid has been seen; the rest is unexplored."
    seen = sum(len(row) - row.count("?") for row in world.cells)
    share = round(100 * seen / (world.width * world.height))
    return f"Seen {share}% of the {size} grid; the rest is unexplored."
