"""Hand-built WorldStates for the lgrl_shared tests (pydantic models, no env needed)."""

from __future__ import annotations

from lgrl_shared.schemas import AgentState, ObjectRef, WorldObject, WorldState


def obj(type_: str, color: str | None, pos: tuple[int, int], state: str | None = None, visible: bool = True) -> WorldObject:
    return WorldObject(type=type_, color=color, pos=pos, state=state, visible=visible)


def world(
    objects: list[WorldObject],
    agent: tuple[int, int] = (3, 3),
    facing: str = "north",
    carrying: tuple[str, str | None] | None = None,
    observability: str = "full",
    size: tuple[int, int] = (11, 6),
    cells: list[str] | None = None,
    mission: str = "pick up the purple box",
) -> WorldState:
    return WorldState(
        env_id="Test-v0",
        mission=mission,
        step=0,
        max_steps=100,
        observability=observability,
        width=size[0],
        height=size[1],
        agent=AgentState(
            pos=agent, dir=facing, carrying=ObjectRef(type=carrying[0], color=carrying[1]) if carrying else None
        ),
        objects=objects,
        cells=cells,
    )


# UnlockPickup-like: a green key beside the agent, the green door locked, the purple box behind it.
UNLOCK = world([obj("key", "green", (4, 3)), obj("door", "green", (5, 4), "locked"), obj("box", "purple", (8, 1))])
# The same room while the agent carries the green key.
UNLOCK_CARRYING = world(
    [obj("door", "green", (5, 4), "locked"), obj("box", "purple", (8, 1))], carrying=("key", "green")
)
# KeyCorridor-like: several doors (two red ones), one locked; a key and a ball.
CORRIDOR = world(
    [
        obj("door", "red", (5, 1), "closed"),
        obj("door", "blue", (5, 4), "closed"),
        obj("door", "purple", (7, 2), "locked"),
        obj("door", "red", (9, 4), "closed"),
        obj("door", "grey", (2, 5), "open"),
        obj("key", "purple", (1, 1)),
        obj("ball", "yellow", (8, 3)),
    ],
    agent=(4, 2),
    facing="east",
    mission="pick up the yellow ball",
)
# Partial view: a closed blue door and a yellow key seen, no ball yet.
PARTIAL = world(
    [obj("door", "blue", (5, 3), "closed"), obj("key", "yellow", (2, 2))],
    observability="partial",
    mission="pick up the red ball",
)
# DoorKey-like, the agent carrying the yellow key; the door is open already.
DOORKEY_OPEN = world(
    [obj("door", "yellow", (4, 2), "open"), obj("goal", None, (6, 5))],
    agent=(2, 2),
    facing="east",
    carrying=("key", "yellow"),
    size=(8, 8),
    mission="use the key to open the door and then get to the goal",
)
