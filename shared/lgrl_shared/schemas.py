"""Wire contract of planner API v1: the single source of both the planner and the trainer.

Every model forbids unknown fields and bounds its sizes, so a malformed request fails at the
boundary with a 422 that names the field, instead of deep inside a backend.
"""

from __future__ import annotations

from typing import Annotated, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, SerializerFunctionWrapHandler, field_validator, model_serializer, model_validator

API_VERSION = "v1"

ObjectType = Literal["key", "ball", "box", "door", "goal", "lava", "wall"]
Color = Literal["red", "green", "blue", "purple", "yellow", "grey"]
DoorState = Literal["open", "closed", "locked"]
Direction = Literal["east", "south", "west", "north"]
Observability = Literal["partial", "full"]
Verb = Literal["go_to", "pick_up", "drop", "open", "close", "search", "put_next"]
Location = Literal["front", "behind", "left", "right"]

OBJECT_TYPES: tuple[str, ...] = ("key", "ball", "box", "door", "goal", "lava", "wall")
COLORS: tuple[str, ...] = ("red", "green", "blue", "purple", "yellow", "grey")
DIRECTIONS: tuple[str, ...] = ("east", "south", "west", "north")  # Minigrid agent_dir 0..3
VERBS: tuple[str, ...] = ("go_to", "pick_up", "drop", "open", "close", "search", "put_next")
LOCATIONS: tuple[str, ...] = ("front", "behind", "left", "right")

MAX_GRID = 64
MAX_OBJECTS = 512
MAX_HISTORY = 128
MAX_MISSION_CHARS = 512
MAX_TEXT_CHARS = 256
MAX_ID_CHARS = 128

# One character per cell of `WorldState.cells` (row y, column x).
CELL_CODES: dict[str, str] = {
    "?": "unseen",
    ".": "empty",
    "#": "wall",
    "D": "door",
    "K": "key",
    "A": "ball",
    "B": "box",
    "G": "goal",
    "V": "lava",
}

Identifier = Annotated[str, Field(min_length=1, max_length=MAX_ID_CHARS, pattern=r"^[A-Za-z0-9_.:\-]+$")]
Position = Annotated[tuple[int, int], Field(description="[x, y], x to the east, y to the south")]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class _OmitsNewNulls(_Strict):
    """Leaves the optional fields added after v1's first release (`omitted_when_null`) out of
    its JSON while they are null, so an answer without them is byte for byte what it was: older
    clients (extra="forbid") still read it, and cache keys and golden files do not move."""

    omitted_when_null: ClassVar[frozenset[str]] = frozenset()

    @model_serializer(mode="wrap")
    def _omit_new_nulls(self, handler: SerializerFunctionWrapHandler) -> dict:
        data = handler(self)
        for name in self.omitted_when_null:
            if name in data and data[name] is None:
                del data[name]
        return data


class ObjectRef(_OmitsNewNulls):
    """An object named by type and colour; colour is null where the type has none (goal, lava, wall).

    `loc` is BabyAI's location qualifier ("the ball in front of you"): it is relative to the
    agent's pose at the start of the episode (WorldState.start) and holds only for objects of the
    room the agent started in, as BabyAI's verifier reads it. Null for everything else.
    """

    omitted_when_null: ClassVar[frozenset[str]] = frozenset({"loc"})

    type: ObjectType
    color: Color | None = None
    loc: Location | None = None


class WorldObject(_Strict):
    type: ObjectType
    color: Color | None = None
    pos: Position
    state: DoorState | None = Field(default=None, description="doors only")
    visible: bool = Field(default=True, description="in the agent's current 7x7 view")

    @model_validator(mode="after")
    def _state_only_on_doors(self) -> WorldObject:
        if self.type == "door" and self.state is None:
            raise ValueError("a door needs a state: open, closed or locked")
        if self.type != "door" and self.state is not None:
            raise ValueError(f"state is for doors only, not for a {self.type}")
        return self

    def ref(self) -> ObjectRef:
        return ObjectRef(type=self.type, color=self.color)


class AgentState(_Strict):
    pos: Position
    dir: Direction
    carrying: ObjectRef | None = None


class AgentPose(_Strict):
    """Where the agent stood and faced at one step (WorldState.start: the episode's first)."""

    pos: Position
    dir: Direction


class WorldState(_OmitsNewNulls):
    """What the trainer knows of one episode at one step."""

    omitted_when_null: ClassVar[frozenset[str]] = frozenset({"start"})

    env_id: str = Field(min_length=1, max_length=MAX_ID_CHARS)
    mission: str = Field(min_length=1, max_length=MAX_MISSION_CHARS)
    step: int = Field(ge=0, le=1_000_000)
    max_steps: int = Field(ge=1, le=1_000_000)
    observability: Observability = "partial"
    width: int = Field(ge=1, le=MAX_GRID)
    height: int = Field(ge=1, le=MAX_GRID)
    agent: AgentState
    start: AgentPose | None = Field(
        default=None,
        description="the agent's pose at the episode's start: what BabyAI's 'in front of you / on your left / "
        "behind you' are relative to; needed only for missions that use them",
    )
    objects: list[WorldObject] = Field(default_factory=list, max_length=MAX_OBJECTS)
    cells: list[Annotated[str, Field(max_length=MAX_GRID)]] | None = Field(
        default=None,
        max_length=MAX_GRID,
        description="known grid, one string per row y, one code per cell x: " + ", ".join(
            f"'{c}' {n}" for c, n in CELL_CODES.items()
        ),
    )

    @model_validator(mode="after")
    def _fits_grid(self) -> WorldState:
        def inside(pos: tuple[int, int]) -> bool:
            return 0 <= pos[0] < self.width and 0 <= pos[1] < self.height

        if not inside(self.agent.pos):
            raise ValueError(f"agent.pos {list(self.agent.pos)} is outside the {self.width}x{self.height} grid")
        for i, obj in enumerate(self.objects):
            if not inside(obj.pos):
                raise ValueError(f"objects[{i}].pos {list(obj.pos)} is outside the {self.width}x{self.height} grid")
        if self.cells is not None:
            if len(self.cells) != self.height:
                raise ValueError(f"cells has {len(self.cells)} rows, height is {self.height}")
            for y, row in enumerate(self.cells):
                if len(row) != self.width:
                    raise ValueError(f"cells[{y}] has {len(row)} columns, width is {self.width}")
                bad = set(row) - CELL_CODES.keys()
                if bad:
                    raise ValueError(f"cells[{y}] has unknown codes {sorted(bad)}; allowed: {''.join(CELL_CODES)}")
        return self

    def objects_at(self, pos: tuple[int, int]) -> list[WorldObject]:
        return [o for o in self.objects if tuple(o.pos) == tuple(pos)]


class Subgoal(_OmitsNewNulls):
    """One step of a plan. `text` is the canonical form (lgrl_shared.grammar.canonical_text).

    `target` is the second object of `put_next` ("put the red ball next to the blue key": object
    red ball, target blue key) and null for every other verb.
    """

    omitted_when_null: ClassVar[frozenset[str]] = frozenset({"target"})

    verb: Verb
    object: ObjectRef
    target: ObjectRef | None = None
    text: str = Field(min_length=1, max_length=MAX_TEXT_CHARS)

    @model_validator(mode="after")
    def _target_only_for_put_next(self) -> Subgoal:
        if (self.verb == "put_next") != (self.target is not None):
            raise ValueError("put_next needs a target object, and only put_next has one")
        return self


class PlanRequest(_Strict):
    run_id: Identifier
    episode_id: Identifier
    world: WorldState
    history: list[Subgoal] = Field(default_factory=list, max_length=MAX_HISTORY, description="completed subgoals, oldest first")
    backend: str | None = Field(default=None, max_length=64, description="override the service's backend chain")
    request_id: Identifier | None = Field(
        default=None,
        description="idempotency key, unique within the run: a retry of the same decision sends the same id, "
        "and the service records the decision once (the trace id is derived from run_id and request_id)",
    )

    model_config = ConfigDict(
        extra="forbid",
        frozen=True,
        json_schema_extra={
            "examples": [
                {
                    "run_id": "run-1",
                    "episode_id": "ep-0",
                    "world": {
                        "env_id": "MiniGrid-UnlockPickup-v0",
                        "mission": "pick up the purple box",
                        "step": 0,
                        "max_steps": 288,
                        "observability": "full",
                        "width": 11,
                        "height": 6,
                        "agent": {"pos": [2, 3], "dir": "east", "carrying": None},
                        "objects": [
                            {"type": "key", "color": "purple", "pos": [3, 1]},
                            {"type": "door", "color": "purple", "pos": [5, 3], "state": "locked"},
                            {"type": "box", "color": "purple", "pos": [8, 2]},
                        ],
                    },
                    "history": [],
                }
            ]
        },
    )


class PlanResponse(_Strict):
    subgoal: Subgoal
    plan: list[Subgoal] = Field(description="remaining plan as the backend sees it; first = subgoal")
    backend: str
    cached: bool = False
    trace_id: str
    latency_ms: float = Field(ge=0)

    @field_validator("plan")
    @classmethod
    def _plan_not_empty(cls, plan: list[Subgoal]) -> list[Subgoal]:
        if not plan:
            raise ValueError("plan must hold at least the returned subgoal")
        return plan


UNSUPPORTED_MISSION_ERROR = "unsupported_mission"
"""PlanError.error (HTTP 422) for a mission the planner's grammar cannot read: its detail names the
mission, the reason and the forms it knows. Permanent for that mission, so clients never retry it."""

NO_PLAN_ERROR = "no plan"
"""PlanError.error when the planner understood the world and found no plan for it (say, the box
the mission names was destroyed): an answer, not a fault; clients back off instead of retrying."""


class PlanError(_Strict):
    """One failed item of a batch; the others still answer."""

    error: str
    detail: str | list | dict | None = None
    status: int = 422


class BatchPlanRequest(_Strict):
    requests: list[PlanRequest] = Field(min_length=1, max_length=1024)


class BatchPlanResponse(_Strict):
    responses: list[PlanResponse | PlanError]
