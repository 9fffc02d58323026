"""The rule planner on the mission forms of issue 18, on hand-built WorldStates: exact plans for
sequences, put-next, locations, keys hidden in boxes, goal squares behind doors, moving obstacles
and Memory's cue."""

from __future__ import annotations

from lgrl_planner.backends.rule import pending_tasks, rule_plan
from lgrl_shared.grammar import parse_subgoal, subgoal_of
from lgrl_shared.missions import parse_mission
from lgrl_shared.schemas import AgentPose, ObjectRef
from test_rule import TWO_ROOMS, obj, texts, world  # tests/planner helpers


def done(*subgoal_texts: str):
    return [parse_subgoal(t) for t in subgoal_texts]


def test_then_plans_the_first_phase_and_lists_the_second() -> None:
    w = world(TWO_ROOMS, [obj("door", "red", (5, 3), "closed"), obj("ball", "blue", (8, 2))],
              "open the red door, then go to the blue ball", agent=(3, 3))
    assert texts(rule_plan(w, [])) == ["open the red door", "go to the blue ball"]
    assert texts(rule_plan(w, done("open the red door"))) == ["go to the blue ball"]


def test_after_you_reverses_the_order() -> None:
    w = world(TWO_ROOMS, [obj("key", "green", (1, 1)), obj("ball", "blue", (3, 1))],
              "go to the blue ball after you pick up the green key")
    assert texts(rule_plan(w, [])) == ["pick up the green key", "go to the blue ball"]


def test_pending_tasks_read_history_phase_by_phase() -> None:
    mission = parse_mission("go to a key and go to the ball after you go to the red ball and go to a key")
    # The first key visit counts for the first phase only; the second phase needs its own.
    history = done("go to the red key", "go to the red ball")
    assert [(t.verb, t.object.type, t.object.color) for t in pending_tasks(mission, history)] == [
        ("go_to", "key", None), ("go_to", "ball", None)]
    assert pending_tasks(mission, history + done("go to the red key", "go to the blue ball")) == []


def test_put_next_fetches_then_puts() -> None:
    w = world(TWO_ROOMS, [obj("ball", "red", (1, 1)), obj("key", "blue", (3, 4))], "put the red ball next to the blue key")
    assert texts(rule_plan(w, [])) == ["pick up the red ball", "put the red ball next to the blue key"]
    carrying = world(TWO_ROOMS, [obj("key", "blue", (3, 4))], "put the red ball next to the blue key",
                     carrying=ObjectRef(type="ball", color="red"))
    plan = rule_plan(carrying, [])
    assert texts(plan) == ["put the red ball next to the blue key"]
    assert plan[0] == subgoal_of("put_next", ObjectRef(type="ball", color="red"), ObjectRef(type="key", color="blue"))


def test_an_open_door_a_task_names_is_closed_and_opened_again() -> None:
    w = world(TWO_ROOMS, [obj("door", "red", (5, 3), "open")], "open the red door", agent=(4, 3))
    assert texts(rule_plan(w, [])) == ["close the red door", "open the red door"]


def test_a_key_nowhere_known_is_looked_for_in_a_box() -> None:
    w = world(TWO_ROOMS, [obj("box", "grey", (2, 1)), obj("door", "purple", (5, 3), "locked"), obj("ball", "blue", (8, 2))],
              "pick up the blue ball")
    assert texts(rule_plan(w, [])) == [
        "open the grey box", "pick up the purple key", "open the purple door", "drop the purple key", "pick up the blue ball"]


def test_a_box_the_mission_names_is_never_opened() -> None:
    w = world(TWO_ROOMS, [obj("box", "grey", (2, 1)), obj("door", "purple", (5, 3), "locked")], "pick up the grey box")
    assert texts(rule_plan(w, [])) == ["pick up the grey box"]


def test_closed_doors_on_the_way_to_a_goal_square_are_subgoals() -> None:
    w = world(TWO_ROOMS, [obj("door", "yellow", (5, 3), "closed"), obj("goal", None, (8, 2))], "traverse the rooms to get to the goal")
    assert texts(rule_plan(w, [])) == ["open the yellow door", "go to the goal"]


def test_a_ball_on_the_way_to_a_goal_square_is_left_to_the_executor() -> None:
    corridor = ["#######", "#.....#", "#######"]
    w = world(corridor, [obj("ball", "blue", (3, 1)), obj("goal", None, (5, 1))], "get to the green goal square", agent=(1, 1))
    assert texts(rule_plan(w, [])) == ["go to the goal"]


def test_located_objects_keep_their_location() -> None:
    w = world(TWO_ROOMS, [obj("ball", "red", (3, 1)), obj("ball", "green", (1, 4 - 1))], "pick up the ball in front of you",
              agent=(2, 3)).model_copy(update={"start": AgentPose(pos=(2, 3), dir="east")})
    assert texts(rule_plan(w, [])) == ["pick up the red ball in front of you"]


def test_memory_names_the_object_like_the_cue() -> None:
    hallway = ["#########", "#.......#", "#.......#", "#.......#", "#########"]
    start = AgentPose(pos=(3, 2), dir="east")
    full = world(hallway, [obj("key", "green", (1, 1)), obj("key", "green", (7, 1)), obj("ball", "green", (7, 3))],
                 "go to the matching object at the end of the hallway", agent=(3, 2)).model_copy(update={"start": start})
    assert texts(rule_plan(full, [])) == ["go to the green key in front of you"]
    unseen = world(["?????????", "?.......?", "??......?", "?.......?", "?????????"], [],
                   "go to the matching object at the end of the hallway", agent=(3, 2), observability="partial")
    assert texts(rule_plan(unseen.model_copy(update={"start": start}), [])) == [
        "search for the key behind you", "go to the key in front of you"]
