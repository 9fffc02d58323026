"""BabyAI's location qualifiers ("the ball in front of you", "a door on your left") on a WorldState.

BabyAI reads a location once, at the episode's start: an object is "in front of you" when it lies
in the half-plane ahead of the agent's starting pose, and only objects of the room the agent
started in count. The trainer checks completion on the live env by object identity (exact); this
module is the planner's reading of the same rule from a WorldState, whose `start` holds the pose
and whose known cells bound the room: a flood fill from the start cell that stops at walls and
doors, doors in its boundary included. Unseen cells are crossed, so under partial observability
the room may look larger than it is until its walls are seen; the planner then merely considers
more candidates, and the executor, which checks identity, still goes to the right one.
"""

from __future__ import annotations

from lgrl_shared.schemas import AgentPose, WorldState

_DIR_VEC: dict[str, tuple[int, int]] = {"east": (1, 0), "south": (0, 1), "west": (-1, 0), "north": (0, -1)}


def in_half_plane(loc: str, start_pos: tuple[int, int], start_dir: tuple[int, int], pos: tuple[int, int]) -> bool:
    """BabyAI's test: `pos` lies on the `loc` side ("front", "behind", "left", "right") of the pose."""
    vx, vy = pos[0] - start_pos[0], pos[1] - start_pos[1]
    fx, fy = start_dir
    ahead = vx * fx + vy * fy
    right = vx * -fy + vy * fx  # facing east (1, 0), the right hand points south (0, 1)
    return {"front": ahead > 0, "behind": ahead < 0, "left": right < 0, "right": right > 0}[loc]


def start_room(world: WorldState) -> set[tuple[int, int]] | None:
    """Cells of the room the agent started in, as the known grid shows it; None without `start`."""
    if world.start is None or world.cells is None:
        return None
    start = (int(world.start.pos[0]), int(world.start.pos[1]))
    room = {start}
    stack = [start]
    while stack:
        x, y = stack.pop()
        for n in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
            if n in room or not (0 <= n[0] < world.width and 0 <= n[1] < world.height):
                continue
            code = world.cells[n[1]][n[0]]
            if code == "#":
                continue
            room.add(n)
            if code != "D":  # a door bounds the room: it belongs to it, what lies beyond does not
                stack.append(n)
    return room


def at_location(world: WorldState, pos: tuple[int, int], loc: str | None, room: set[tuple[int, int]] | None) -> bool:
    """Whether an object at `pos` fits `loc` in `world` (True for no location, or no start pose)."""
    if loc is None or world.start is None:
        return True
    if room is not None and tuple(pos) not in room:
        return False
    return in_half_plane(loc, tuple(world.start.pos), _DIR_VEC[world.start.dir], tuple(pos))


def pose_of(world: WorldState) -> AgentPose:
    """The agent's current pose (what `start` is at step 0)."""
    return AgentPose(pos=world.agent.pos, dir=world.agent.dir)
