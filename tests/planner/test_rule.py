"""The rule-based planner on hand-built WorldStates: exact plans for each situation it handles."""

from __future__ import annotations

import pytest

from lgrl_planner.backends.rule import NoPlanError, RuleOptions, rule_plan
from lgrl_shared.grammar import canonical_text, make_subgoal, subgoal_of
from lgrl_shared.schemas import AgentState, ObjectRef, WorldObject, WorldState

# Two rooms split by a wall at x=5 with a door at (5, 3); codes as in schemas.CELL_CODES.
TWO_ROOMS = [
    "###########",
    "#....#....#",
    "#....#....#",
    "#....D....#",
    "#....#....#",
    "###########",
]


def world(
    cells: list[str],
    objects: list[WorldObject],
    mission: str,
    agent: tuple[int, int] = (2, 3),
    carrying: ObjectRef | None = None,
    observability: str = "full",
) -> WorldState:
    codes = {"key": "K", "ball": "A", "box": "B", "door": "D", "goal": "G"}
    rows = [list(r) for r in cells]
    for o in objects:
        if rows[o.pos[1]][o.pos[0]] != "?":
            rows[o.pos[1]][o.pos[0]] = codes[o.type]
    return WorldState(
        env_id="test",
        mission=mission,
        step=0,
        max_steps=100,
        observability=observability,
        width=len(cells[0]),
        height=len(cells),
        agent=AgentState(pos=agent, dir="east", carrying=carrying),
        objects=objects,
        cells=["".join(r) for r in rows],
    )


def obj(t: str, color: str | None, pos: tuple[int, int], state: str | None = None) -> WorldObject:
    return WorldObject(type=t, color=color, pos=pos, state=state)


def texts(plan) -> list[str]:
    return [sg.text for sg in plan]


def test_locked_door_and_its_key():
    w = world(
        TWO_ROOMS,
        [obj("key", "purple", (1, 1)), obj("door", "purple", (5, 3), "locked"), obj("box", "purple", (8, 2))],
        "pick up the purple box",
    )
    assert texts(rule_plan(w, [])) == [
        "pick up the purple key",
        "open the purple door",
        "drop the purple key",
        "pick up the purple box",
    ]


def test_key_already_carried_goes_straight_to_the_door():
    w = world(
        TWO_ROOMS,
        [obj("door", "purple", (5, 3), "locked"), obj("box", "purple", (8, 2))],
        "pick up the purple box",
        agent=(4, 3),
        carrying=ObjectRef(type="key", color="purple"),
    )
    assert texts(rule_plan(w, [])) == ["open the purple door", "drop the purple key", "pick up the purple box"]


def test_wrong_object_carried_is_dropped_first():
    w = world(
        TWO_ROOMS,
        [obj("door", "grey", (5, 3), "open"), obj("ball", "red", (8, 2))],
        "pick up the red ball",
        carrying=ObjectRef(type="key", color="blue"),
    )
    assert texts(rule_plan(w, [])) == ["drop the blue key", "pick up the red ball"]


def test_ball_blocking_the_door_is_moved_before_the_key_is_fetched():
    w = world(
        TWO_ROOMS,
        [
            obj("ball", "grey", (4, 3)),
            obj("door", "yellow", (5, 3), "locked"),
            obj("key", "yellow", (1, 4)),
            obj("box", "purple", (6, 1)),
        ],
        "pick up the purple box",
        agent=(1, 2),
    )
    assert texts(rule_plan(w, [])) == [
        "pick up the grey ball",
        "drop the grey ball",
        "pick up the yellow key",
        "open the yellow door",
        "drop the yellow key",
        "pick up the purple box",
    ]


def test_closed_doors_on_the_way_are_left_to_the_executor():
    w = world(TWO_ROOMS, [obj("door", "red", (5, 3), "closed"), obj("ball", "green", (8, 2))], "go to the green ball")
    assert texts(rule_plan(w, [])) == ["go to the green ball"]


DOORS = RuleOptions(door_subgoals="all")


def test_door_subgoals_all_names_the_closed_door_on_the_way():
    w = world(TWO_ROOMS, [obj("door", "red", (5, 3), "closed"), obj("ball", "green", (8, 2))], "go to the green ball")
    assert texts(rule_plan(w, [], DOORS)) == ["open the red door", "go to the green ball"]


# KeyCorridor in small: the agent in the corridor (x 5-7), the key's room behind a closed door at
# (4, 2), the ball's room behind a locked door at (8, 2).
CORRIDOR = [
    "###########",
    "#...#...#.#",
    "#...D...D.#",
    "#...#...#.#",
    "###########",
]


@pytest.mark.parametrize("closed_colour, expected_first", [("blue", "open the blue door"), ("yellow", "pick up the yellow key")])
def test_door_subgoals_all_names_a_door_only_when_its_colour_is_unique(closed_colour, expected_first):
    # "open the yellow door" beside a locked yellow door would name either: that door is left to
    # the executor, as without the option.
    w = world(
        CORRIDOR,
        [obj("key", "yellow", (1, 1)), obj("door", closed_colour, (4, 2), "closed"),
         obj("door", "yellow", (8, 2), "locked"), obj("ball", "purple", (9, 1))],
        "pick up the purple ball",
        agent=(6, 2),
    )
    plan = texts(rule_plan(w, [], DOORS))
    assert plan[0] == expected_first
    assert plan[-3:] == ["open the yellow door", "drop the yellow key", "pick up the purple ball"]
    assert texts(rule_plan(w, [])) == plan[-4:]  # the default: the same plan without the first door


def test_door_subgoals_must_be_known():
    with pytest.raises(ValueError, match="door_subgoals must be one of goal, all"):
        RuleOptions(door_subgoals="some")


def test_approach_puts_a_go_to_before_each_pick_up():
    w = world(
        TWO_ROOMS,
        [obj("key", "purple", (1, 1)), obj("door", "purple", (5, 3), "locked"), obj("box", "purple", (8, 2))],
        "pick up the purple box",
    )
    assert texts(rule_plan(w, [], RuleOptions(approach=True))) == [
        "go to the purple key",
        "pick up the purple key",
        "open the purple door",
        "drop the purple key",
        "go to the purple box",
        "pick up the purple box",
    ]


def test_approach_is_skipped_where_the_agent_faces_the_object_or_has_just_gone_to_it():
    w = world(TWO_ROOMS, [obj("ball", "green", (3, 3))], "pick up the green ball", agent=(2, 3))  # facing east
    assert texts(rule_plan(w, [], RuleOptions(approach=True))) == ["pick up the green ball"]
    far = world(TWO_ROOMS, [obj("ball", "green", (1, 1))], "pick up the green ball", agent=(3, 3))
    assert texts(rule_plan(far, [], RuleOptions(approach=True))) == ["go to the green ball", "pick up the green ball"]
    went = [subgoal_of("go_to", ObjectRef(type="ball", color="green"))]
    assert texts(rule_plan(far, went, RuleOptions(approach=True))) == ["pick up the green ball"]


def test_options_identity_names_only_what_differs_from_the_default():
    assert RuleOptions().identity() == {}
    assert RuleOptions(door_subgoals="all", approach=True).identity() == {"door_subgoals": "all", "approach": True}


def test_doorkey_keeps_the_key_lying_in_front_of_its_door():
    w = world(
        TWO_ROOMS,
        [obj("key", "yellow", (4, 3)), obj("door", "yellow", (5, 3), "locked"), obj("goal", None, (9, 4))],
        "use the key to open the door and then get to the goal",
        agent=(1, 1),
    )
    assert texts(rule_plan(w, [])) == ["pick up the yellow key", "open the yellow door", "go to the goal"]


def test_open_mission_without_colour_names_the_door_found():
    w = world(TWO_ROOMS, [obj("key", "green", (3, 1)), obj("door", "green", (5, 3), "locked")], "open the door")
    assert texts(rule_plan(w, [])) == ["pick up the green key", "open the green door"]


def test_target_already_carried_is_the_last_step():
    w = world(TWO_ROOMS, [], "pick up the red ball", carrying=ObjectRef(type="ball", color="red"))
    assert texts(rule_plan(w, [])) == ["pick up the red ball"]


def test_partial_unseen_target_becomes_a_search():
    cells = [
        "######?????",
        "#....#?????",
        "#....#?????",
        "#....??????",
        "#....#?????",
        "######?????",
    ]
    w = world(cells, [], "pick up the purple box", observability="partial")
    assert texts(rule_plan(w, [])) == ["search for the purple box", "pick up the purple box"]


def test_partial_locked_door_with_unseen_key_searches_for_the_key():
    cells = [
        "######?????",
        "#....#?????",
        "#....#?????",
        "#....D?????",
        "#????#?????",
        "######?????",
    ]
    w = world(cells, [obj("door", "blue", (5, 3), "locked")], "pick up the purple box", observability="partial")
    assert texts(rule_plan(w, [])) == [
        "search for the blue key",
        "pick up the blue key",
        "open the blue door",
        "search for the purple box",
        "drop the blue key",
        "pick up the purple box",
    ]


def test_partial_exploration_through_the_only_closed_door_names_it():
    cells = [
        "######?????",
        "#....#?????",
        "#....#?????",
        "#....D?????",
        "#....#?????",
        "######?????",
    ]
    w = world(cells, [obj("door", "grey", (5, 3), "closed")], "go to the red ball", observability="partial")
    assert texts(rule_plan(w, [])) == ["open the grey door", "search for the red ball", "go to the red ball"]


def test_unknown_mission_raises_no_plan():
    w = world(TWO_ROOMS, [], "fly to the moon")
    with pytest.raises(NoPlanError) as exc:
        rule_plan(w, [])
    assert "unknown mission" in exc.value.reason


def test_full_view_without_the_target_raises_no_plan():
    w = world(TWO_ROOMS, [], "pick up the red ball")
    with pytest.raises(NoPlanError, match="no red ball"):
        rule_plan(w, [])


def test_walled_off_target_raises_no_plan():
    cells = ["#######", "#..#..#", "#######"]
    w = world(cells, [obj("ball", "red", (5, 1))], "go to the red ball", agent=(1, 1))
    with pytest.raises(NoPlanError, match="cannot be reached|walled off"):
        rule_plan(w, [])


def test_a_plan_going_round_in_circles_is_refused():
    w = world(TWO_ROOMS, [obj("ball", "red", (8, 2)), obj("door", "red", (5, 3), "open")], "go to the red ball")
    history = [make_subgoal("open", "door", "red")] * 16
    with pytest.raises(NoPlanError, match="round in circles"):
        rule_plan(w, history)


@pytest.mark.parametrize(
    "mission",
    ["pick up the purple box", "use the key to open the door and then get to the goal", "open the purple door"],
)
def test_plan_texts_are_canonical(mission):
    w = world(
        TWO_ROOMS,
        [
            obj("key", "purple", (1, 1)),
            obj("door", "purple", (5, 3), "locked"),
            obj("box", "purple", (8, 2)),
            obj("goal", None, (9, 4)),
        ],
        mission,
    )
    plan = rule_plan(w, [])
    assert plan
    for sg in plan:
        assert sg.text == canonical_text(sg.verb, sg.object)


def test_deterministic():
    w = world(TWO_ROOMS, [obj("key", "red", (1, 1)), obj("door", "red", (5, 3), "locked"), obj("ball", "red", (8, 2))],
              "pick up the red ball")
    assert rule_plan(w, []) == rule_plan(w, [])
