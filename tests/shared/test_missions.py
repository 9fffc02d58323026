"""The mission language (lgrl_shared.missions) and the subgoal forms it brought: exact readings of
every mission form, the refusals, the canonical texts of put-next and located objects, and the
parser's readings of how a language model writes them."""

from __future__ import annotations

import pytest

from lgrl_shared.grammar import SubgoalParseError, canonical_text, parse_subgoal, subgoal_of
from lgrl_shared.locations import in_half_plane, start_room
from lgrl_shared.missions import KNOWN_FORMS, Desc, Task, UnsupportedMission, parse_mission, uses_start_pose
from lgrl_shared.schemas import AgentPose, AgentState, ObjectRef, Subgoal, WorldObject, WorldState

D = Desc


def T(verb: str, obj: Desc, target: Desc | None = None) -> Task:  # noqa: N802  (reads like the tables)
    return Task(verb, obj, target)


MISSIONS = [
    # BabyAI: one action, "and", ", then", "after you", locations, "a"/"the", "object"
    ("go to the red door", "babyai", ((T("go_to", D("door", "red")),),)),
    ("pick up a ball on your left", "babyai", ((T("pick_up", D("ball", None, "left")),),)),
    ("open the door in front of you", "babyai", ((T("open", D("door", None, "front")),),)),
    ("pick up the green object", "babyai", ((T("pick_up", D(None, "green")),),)),
    ("put the red ball next to a blue key", "babyai", ((T("put_next", D("ball", "red"), D("key", "blue")),),)),
    ("go to the green door and go to the yellow ball", "babyai",
     ((T("go_to", D("door", "green")), T("go_to", D("ball", "yellow"))),)),
    ("open the yellow door, then open the green door", "babyai",
     ((T("open", D("door", "yellow")),), (T("open", D("door", "green")),))),
    ("open the purple door after you open the red door", "babyai",
     ((T("open", D("door", "red")),), (T("open", D("door", "purple")),))),
    ("put the red box next to a grey door and open a purple door after you pick up a key and go to the yellow box",
     "babyai",
     ((T("pick_up", D("key")), T("go_to", D("box", "yellow"))),
      (T("put_next", D("box", "red"), D("door", "grey")), T("open", D("door", "purple"))))),
    ("put a ball next to the green door behind you", "babyai",
     ((T("put_next", D("ball"), D("door", "green", "behind")),),)),
    # Minigrid's own forms
    ("get to the green goal square", "goal", ((T("go_to", D("goal")),),)),
    ("avoid the lava and get to the green goal square", "goal", ((T("go_to", D("goal")),),)),
    ("find the opening and get to the green goal square", "goal", ((T("go_to", D("goal")),),)),
    ("reach the goal", "goal", ((T("go_to", D("goal")),),)),
    ("traverse the rooms to get to the goal", "goal", ((T("go_to", D("goal")),),)),
    ("use the key to open the door and then get to the goal", "door_key", ((T("go_to", D("goal")),),)),
    ("get the yellow key from the grey room, unlock the yellow door and go to the goal", "locked_room",
     ((T("pick_up", D("key", "yellow")),), (T("open", D("door", "yellow")),), (T("go_to", D("goal")),))),
    ("open the red door then the blue door", "doors_in_order",
     ((T("open", D("door", "red")),), (T("open", D("door", "blue")),))),
    ("you must fetch a grey ball", "fetch", ((T("pick_up", D("ball", "grey")),),)),
    ("go get a blue key", "fetch", ((T("pick_up", D("key", "blue")),),)),
    ("put the blue ball near the green box", "put_near", ((T("put_next", D("ball", "blue"), D("box", "green")),),)),
    ("go to the matching object at the end of the hallway", "memory", ((T("go_to", D(None, None, "front")),),)),
]


@pytest.mark.parametrize(("text", "form", "phases"), MISSIONS)
def test_mission_forms_read_exactly(text: str, form: str, phases) -> None:
    mission = parse_mission(text)
    assert mission.form == form
    assert mission.phases == phases
    assert parse_mission(text.upper() + ".") == mission  # case and a final full stop do not matter


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("", "empty"),
        ("fly to the moon", "unknown mission"),
        ("open the red ball", "only doors are opened"),
        ("pick up the red door", "doors are not picked up"),
        ("go to the red ball and", "unknown mission"),
    ],
)
def test_refused_missions_say_why_and_name_the_forms(text: str, reason: str) -> None:
    with pytest.raises(UnsupportedMission, match=reason) as exc:
        parse_mission(text)
    assert exc.value.forms == KNOWN_FORMS and len(KNOWN_FORMS) >= 9


def test_tasks_are_done_by_the_subgoals_that_carry_them_out() -> None:
    any_key = T("go_to", D("key"))
    assert any_key.done_by(subgoal_of("go_to", ObjectRef(type="key", color="red")))
    assert not any_key.done_by(subgoal_of("pick_up", ObjectRef(type="key", color="red")))
    located = T("pick_up", D("ball", None, "left"))
    assert located.done_by(subgoal_of("pick_up", ObjectRef(type="ball", color="blue", loc="left")))
    assert not located.done_by(subgoal_of("pick_up", ObjectRef(type="ball", color="blue")))
    put = T("put_next", D("ball", "red"), D("door"))
    done = subgoal_of("put_next", ObjectRef(type="ball", color="red"), ObjectRef(type="door", color="grey"))
    assert put.done_by(done)
    assert not put.done_by(subgoal_of("put_next", ObjectRef(type="ball", color="red"), ObjectRef(type="key")))
    anything_green = T("pick_up", D(None, "green"))
    assert anything_green.done_by(subgoal_of("pick_up", ObjectRef(type="box", color="green")))


def test_start_pose_is_needed_by_located_and_memory_missions_only() -> None:
    assert uses_start_pose("open the door on your left")
    assert uses_start_pose("put a ball next to the green door behind you")
    assert uses_start_pose("go to the matching object at the end of the hallway")
    assert not uses_start_pose("you must fetch a grey ball")
    assert not uses_start_pose("fly to the moon")


CANONICAL = [
    (("put_next", ObjectRef(type="ball", color="red"), ObjectRef(type="key", color="blue")),
     "put the red ball next to the blue key"),
    (("put_next", ObjectRef(type="box"), ObjectRef(type="door", color="grey", loc="behind")),
     "put the box next to the grey door behind you"),
    (("pick_up", ObjectRef(type="ball", loc="front"), None), "pick up the ball in front of you"),
    (("open", ObjectRef(type="door", color="red", loc="left"), None), "open the red door on your left"),
    (("go_to", ObjectRef(type="key", color="green", loc="right"), None), "go to the green key on your right"),
    (("search", ObjectRef(type="key", loc="behind"), None), "search for the key behind you"),
    (("open", ObjectRef(type="box", color="grey"), None), "open the grey box"),
    (("go_to", ObjectRef(type="goal"), None), "go to the goal"),
]


@pytest.mark.parametrize(("args", "text"), CANONICAL)
def test_canonical_texts_of_the_new_forms_round_trip(args, text: str) -> None:
    verb, obj, target = args
    assert canonical_text(verb, obj, target) == text
    subgoal = subgoal_of(verb, obj, target)
    assert subgoal.text == text
    assert parse_subgoal(text) == subgoal


@pytest.mark.parametrize(
    ("written", "canonical"),
    [
        ("Place the red ball near the blue key.", "put the red ball next to the blue key"),
        ("**Subgoal:** put the box beside the grey door behind you", "put the box next to the grey door behind you"),
        ("put down the yellow key next to the door", "put the yellow key next to the door"),
        ("grab the ball to your left", "pick up the ball on your left"),
        ("unlock the box", "open the box"),
        ("drop the red ball", "drop the red ball"),  # no second object: still a plain drop
    ],
)
def test_language_model_phrasings_of_the_new_forms(written: str, canonical: str) -> None:
    assert parse_subgoal(written).text == canonical


def test_put_next_needs_a_target_and_a_pickable_object() -> None:
    with pytest.raises(SubgoalParseError, match="cannot be picked up"):
        parse_subgoal("put the red door next to the blue key")
    with pytest.raises(SubgoalParseError):
        canonical_text("put_next", ObjectRef(type="ball"))
    with pytest.raises(ValueError, match="put_next needs a target"):
        Subgoal(verb="put_next", object=ObjectRef(type="ball"), text="put the ball")


def test_new_null_fields_stay_off_the_wire() -> None:
    """Answers without the new fields are byte for byte what older clients read."""
    plain = subgoal_of("pick_up", ObjectRef(type="key", color="red"))
    assert plain.model_dump_json() == '{"verb":"pick_up","object":{"type":"key","color":"red"},"text":"pick up the red key"}'
    located = subgoal_of("pick_up", ObjectRef(type="key", loc="left"))
    assert '"loc":"left"' in located.model_dump_json() and '"target"' not in located.model_dump_json()
    assert Subgoal.model_validate_json(located.model_dump_json()) == located


# A 7x5 room around the agent at (3, 2) facing east, a door in the east wall, a second room beyond.
ROOM = [
    "###########",
    "#.....#...#",
    "#.....D...#",
    "#.....#...#",
    "###########",
]


def _world(start_dir: str = "east") -> WorldState:
    objects = [
        WorldObject(type="ball", color="red", pos=(5, 1)),  # ahead, left
        WorldObject(type="ball", color="blue", pos=(1, 3)),  # behind, right
        WorldObject(type="door", color="grey", pos=(6, 2), state="closed"),  # ahead, in the wall
        WorldObject(type="ball", color="green", pos=(8, 2)),  # beyond the door: another room
    ]
    return WorldState(
        env_id="test", mission="pick up a ball in front of you", step=3, max_steps=50, observability="full",
        width=11, height=5, agent=AgentState(pos=(1, 1), dir="south"), start=AgentPose(pos=(3, 2), dir=start_dir),
        objects=objects, cells=[r.replace(".", ".") for r in ROOM],
    )


def test_half_planes_are_babyais() -> None:
    east = (1, 0)
    assert in_half_plane("front", (3, 2), east, (5, 1)) and in_half_plane("left", (3, 2), east, (5, 1))
    assert in_half_plane("behind", (3, 2), east, (1, 3)) and in_half_plane("right", (3, 2), east, (1, 3))
    assert not any(in_half_plane(loc, (3, 2), east, (3, 2)) for loc in ("front", "behind", "left", "right"))


def test_start_room_stops_at_walls_and_keeps_its_doors() -> None:
    room = start_room(_world())
    assert (6, 2) in room and (5, 1) in room and (1, 3) in room
    assert (8, 2) not in room and (7, 2) not in room


def test_located_subgoals_resolve_against_the_start_pose() -> None:
    w = _world()
    # "a ball in front of you": of the balls ahead of the start, only the start room's counts.
    assert parse_subgoal("pick up the ball in front of you", w).text == "pick up the red ball in front of you"
    assert parse_subgoal("pick up the ball behind you", w).text == "pick up the blue ball behind you"
    assert parse_subgoal("open the door in front of you", w).text == "open the grey door in front of you"
    with pytest.raises(SubgoalParseError, match="no ball"):
        parse_subgoal("pick up the ball in front of you", _world(start_dir="north").model_copy(
            update={"objects": [WorldObject(type="ball", color="blue", pos=(1, 3))]}))
