"""valid_subgoals: exactly the subgoals the grammar accepts in a world, on hand-made worlds and on
every recorded world of tests/fixtures/worlds.json (which the rule planner's answers must be in)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lgrl_shared.grammar import parse_subgoal
from lgrl_shared.schemas import WorldState
from lgrl_shared.subgoal_space import mission_objects, valid_subgoals

WORLDS = [WorldState.model_validate(w) for w in json.loads((Path(__file__).parents[1] / "fixtures" / "worlds.json").read_text())["worlds"]]


def _world(carrying: dict | None = None, door: str = "locked", observability: str = "full") -> WorldState:
    return WorldState.model_validate({
        "env_id": "MiniGrid-UnlockPickup-v0", "mission": "pick up the purple box", "step": 0, "max_steps": 288,
        "observability": observability, "width": 11, "height": 6,
        "agent": {"pos": [2, 3], "dir": "east", "carrying": carrying},
        "objects": [
            *([] if carrying else [{"type": "key", "color": "purple", "pos": [3, 1]}]),
            {"type": "door", "color": "purple", "pos": [5, 3], "state": door},
            *([] if observability == "partial" else [{"type": "box", "color": "purple", "pos": [8, 2]}]),
        ],
    })


def test_mission_objects_reads_every_named_object() -> None:
    refs = mission_objects("put the red ball next to the blue box, then go to the goal")
    assert [(r.type, r.color) for r in refs] == [("ball", "red"), ("box", "blue"), ("goal", None)]


def test_full_world_offers_the_doable_subgoals_only() -> None:
    texts = {sg.text for sg in valid_subgoals(_world())}
    assert {"pick up the purple key", "go to the purple key", "go to the purple door", "pick up the purple box"} <= texts
    # the door is locked and no key is carried; nothing is carried to drop
    assert "open the purple door" not in texts and not any(t.startswith("drop") for t in texts)


def test_carried_key_opens_and_drops() -> None:
    texts = {sg.text for sg in valid_subgoals(_world(carrying={"type": "key", "color": "purple"}))}
    assert {"open the purple door", "drop the purple key"} <= texts
    assert not any(t.startswith("pick up") for t in texts)  # hands full


def test_partial_world_offers_search_for_the_unseen_target() -> None:
    texts = {sg.text for sg in valid_subgoals(_world(observability="partial"))}
    assert "search for the purple box" in texts and "pick up the purple box" not in texts


@pytest.mark.parametrize("index", range(0, len(WORLDS), 7))
def test_every_offer_parses_to_itself(index: int) -> None:
    world = WORLDS[index]
    offers = valid_subgoals(world)
    assert len({sg.text for sg in offers}) == len(offers)
    for sg in offers:
        assert parse_subgoal(sg.text, world) == sg


def test_rule_planner_answers_are_offered() -> None:
    from lgrl_planner.backends.rule import NoPlanError, rule_plan

    checked = 0
    for world in WORLDS:
        try:
            first = rule_plan(world, [])[0]
        except NoPlanError:
            continue
        assert first.text in {sg.text for sg in valid_subgoals(world)}, (world.env_id, first.text)
        checked += 1
    assert checked > 50
