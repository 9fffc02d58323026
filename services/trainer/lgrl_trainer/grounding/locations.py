"""BabyAI's location qualifiers on the live env, exact: which objects are "in front of you",
"behind you", "on your left" or "on your right" in this episode.

BabyAI fixes them once, at the episode's start, by object identity: the objects of the room the
agent starts in that lie in the half-plane on that side of its starting pose; an object keeps
its location when it is moved later. StartLocations takes the same snapshot at reset, so the
completion check and the scripted executor agree with BabyAI's verifier. The room is Minigrid's
own (RoomGrid.room_from_pos) where the env has rooms, else a flood fill bounded by walls and doors.
"""

from __future__ import annotations

from lgrl_shared.locations import in_half_plane
from lgrl_shared.missions import uses_start_pose
from lgrl_shared.schemas import LOCATIONS
from lgrl_trainer.grounding.world import base_env

_DIR_VEC = ((1, 0), (0, 1), (-1, 0), (0, -1))


def _room_test(env):
    """A function (x, y) -> bool: inside the room the agent stands in now."""
    ax, ay = int(env.agent_pos[0]), int(env.agent_pos[1])
    if hasattr(env, "room_from_pos"):
        room = env.room_from_pos(ax, ay)
        return room.pos_inside
    cells = {(ax, ay)}
    stack = [(ax, ay)]
    while stack:
        x, y = stack.pop()
        for n in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
            if n in cells or not (0 <= n[0] < env.width and 0 <= n[1] < env.height):
                continue
            obj = env.grid.get(*n)
            if obj is not None and obj.type == "wall":
                continue
            cells.add(n)
            if obj is None or obj.type != "door":
                stack.append(n)
    return lambda x, y: (x, y) in cells


class StartLocations:
    """The objects at each location of one episode, by identity, taken at the start."""

    def __init__(self) -> None:
        self.ids: dict[str, set[int]] = {loc: set() for loc in LOCATIONS}
        self.start: tuple[int, int] = (0, 0)
        self.facing: tuple[int, int] = (1, 0)

    def reset(self, env, needed: bool = True) -> None:
        """Snapshot at the episode's start; with `needed` False (no mission word for a location)
        it only clears, so episodes that never use locations pay nothing."""
        for ids in self.ids.values():
            ids.clear()
        if not needed:
            return
        env = base_env(env)
        inside = _room_test(env)
        start = (int(env.agent_pos[0]), int(env.agent_pos[1]))
        facing = _DIR_VEC[int(env.agent_dir)]
        self.start, self.facing = start, facing
        w = env.width
        for i, obj in enumerate(env.grid.grid):
            if obj is None or obj.type == "wall":
                continue
            x, y = i % w, i // w
            if not inside(x, y):
                continue
            for loc, ids in self.ids.items():
                if in_half_plane(loc, start, facing, (x, y)):
                    ids.add(id(obj))

    def fits(self, obj, loc: str | None) -> bool:
        """`obj` (a WorldObj) lies at `loc` as the episode's start fixed it (True for no location)."""
        return loc is None or (obj is not None and id(obj) in self.ids[loc])

    def at(self, loc: str, pos: tuple[int, int]) -> bool:
        """A cell lies on the `loc` side of the starting pose (no room test: for exploring)."""
        return in_half_plane(loc, self.start, self.facing, pos)


def mentions_location(mission: str) -> bool:
    """Whether a mission's planning uses the starting pose (lgrl_shared.missions.uses_start_pose)."""
    return uses_start_pose(mission)
