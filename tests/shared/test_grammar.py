"""The subgoal grammar: canonical round trip, language-model phrasings, and real envs."""

from __future__ import annotations

import pytest
from worldbuild import CORRIDOR, DOORKEY_OPEN, PARTIAL, UNLOCK, UNLOCK_CARRYING

from lgrl_shared.grammar import (
    COLORED_TYPES,
    VERB_OBJECT_TYPES,
    SubgoalParseError,
    canonical_text,
    make_subgoal,
    parse_mission,
    parse_subgoal,
)
from lgrl_shared.schemas import COLORS, OBJECT_TYPES, VERBS, ObjectRef


ONE_OBJECT_VERBS = [v for v in VERBS if v != "put_next"]  # put_next has two objects: tests/shared/test_missions.py


def _valid_triples() -> list[tuple[str, str, str | None]]:
    out = []
    for verb in ONE_OBJECT_VERBS:
        for obj_type in VERB_OBJECT_TYPES[verb]:
            colors = (*COLORS, None) if obj_type in COLORED_TYPES else (None,)
            out.extend((verb, obj_type, c) for c in colors)
    return out


@pytest.mark.parametrize(("verb", "obj_type", "color"), _valid_triples())
def test_canonical_round_trip(verb: str, obj_type: str, color: str | None) -> None:
    subgoal = make_subgoal(verb, obj_type, color)
    assert parse_subgoal(subgoal.text) == subgoal
    assert parse_subgoal(subgoal.text.upper() + ".") == subgoal


def test_round_trip_covers_every_verb_and_pickable_colour() -> None:
    triples = _valid_triples()
    assert {v for v, _, _ in triples} == set(ONE_OBJECT_VERBS)
    # 3 pickable types x 7 colourings x 4 verbs (pick_up, drop, go_to, search), boxes also open,
    # plus doors (go_to, open, close, search) and the goal (go_to, search).
    assert len(triples) == 3 * 7 * 4 + 7 + 7 * 4 + 2


IMPOSSIBLE_PAIRS = [(v, t) for v in ONE_OBJECT_VERBS for t in OBJECT_TYPES if t not in VERB_OBJECT_TYPES[v]]


@pytest.mark.parametrize(("verb", "obj_type"), IMPOSSIBLE_PAIRS)
def test_impossible_pairs_are_rejected_without_a_world(verb: str, obj_type: str) -> None:
    color = "red" if obj_type in COLORED_TYPES else None
    text = canonical_text(verb, ObjectRef(type=obj_type, color=color))
    with pytest.raises(SubgoalParseError):
        parse_subgoal(text)


ACCEPTED = [
    ("Pick up the purple key.", None, "pick up the purple key"),
    ("go to a red door", None, "go to the red door"),
    ("grab the key", UNLOCK, "pick up the green key"),
    ("unlock the locked door", UNLOCK_CARRYING, "open the green door"),
    ("navigate to the ball", CORRIDOR, "go to the yellow ball"),
    ("find the blue box", None, "search for the blue box"),
    ("explore to find the key", PARTIAL, "search for the yellow key"),
    ("Subgoal: open the door", PARTIAL, "open the blue door"),
    ("**Final subgoal:** pick up the key", UNLOCK, "pick up the green key"),
    ("carefully go to the green ball now", None, "go to the green ball"),
    ("Take the gray ball", None, "pick up the grey ball"),
    ("collect the box", UNLOCK, "pick up the purple box"),
    ("walk to the locked door", CORRIDOR, "go to the purple door"),
    ("move towards the open door", CORRIDOR, "go to the grey door"),
    ("head to the key", CORRIDOR, "go to the purple key"),
    ("approach the purple box", UNLOCK, "go to the purple box"),
    ("reach the goal", DOORKEY_OPEN, "go to the goal"),
    ("get to the green goal square", DOORKEY_OPEN, "go to the goal"),
    ("put down the key", UNLOCK_CARRYING, "drop the green key"),
    ("place the key on the floor", UNLOCK_CARRYING, "drop the green key"),
    ("release it", UNLOCK_CARRYING, "drop the green key"),
    ("toggle the green door", UNLOCK_CARRYING, "open the green door"),
    ("shut the grey door", CORRIDOR, "close the grey door"),
    ("close the door", CORRIDOR, "close the grey door"),
    ("look for the red ball", PARTIAL, "search for the red ball"),
    ("locate the ball", PARTIAL, "search for the ball"),
    ("search the area for the blue key", None, "search for the blue key"),
    ("Next subgoal: go to the yellow key", PARTIAL, "go to the yellow key"),
    ("I should open the red door.", CORRIDOR, "open the red door"),
    ("open the door I carry the key for", UNLOCK_CARRYING, "open the green door"),
    ("pick up the key that opens the locked door", CORRIDOR, "pick up the purple key"),
    ("pick up the key for the purple door", None, "pick up the purple key"),
    ("go to the nearest door", CORRIDOR, "go to the red door"),
    ("1. Go to the key (yellow)", None, "go to the yellow key"),
    ("Go to the yellow key, then pick it up.", None, "go to the yellow key"),
    ("don't pick up the ball; grab the purple key", CORRIDOR, "pick up the purple key"),
    ("retrieve the yellow ball", CORRIDOR, "pick up the yellow ball"),
    ("fetch the box", None, "pick up the box"),
    ("Answer: navigate to the blue door and open it", PARTIAL, "go to the blue door"),
    ("GO TO THE RED DOOR!!!", CORRIDOR, "go to the red door"),
    ("Seek the goal", PARTIAL, "search for the goal"),
    ("go pick up the grey ball", None, "pick up the grey ball"),
    ("`open the blue door`", CORRIDOR, "open the blue door"),
    ("open the unlocked door", PARTIAL, "open the blue door"),
    ("Don’t pick up the ball, take the purple key", CORRIDOR, "pick up the purple key"),
    ("drop the one you carry", UNLOCK_CARRYING, "drop the green key"),
]


@pytest.mark.parametrize(("text", "world", "expected"), ACCEPTED, ids=[a[0] for a in ACCEPTED])
def test_language_model_phrasings_accepted(text, world, expected: str) -> None:
    subgoal = parse_subgoal(text, world)
    assert subgoal.text == expected
    assert parse_subgoal(expected) == make_subgoal(subgoal.verb, subgoal.object.type, subgoal.object.color)


REJECTED = [
    ("fly to the moon", None, "no action"),
    ("go to the moon", None, "names no object"),
    ("jump over the wall", None, "no action"),
    ("lock the door", None, "no action"),
    ("pick up the door", None, "cannot be picked up"),
    ("get the lava", None, "cannot be picked up"),
    ("open the lava", None, "only doors and boxes can be opened"),
    ("close the purple box", None, "only doors can be closed"),
    ("go to the wall", None, "cannot go to a wall"),
    ("drop it", None, "say which object"),
    ("", None, "empty"),
    ("   \n", None, "empty"),
    ("pick up the purple ball", UNLOCK, "no purple ball in the known world"),
    ("pick up the red key", CORRIDOR, "no red key in the known world; known: the purple key"),
    ("go to the red ball", PARTIAL, "search for it first"),
    ("search for the red ball", UNLOCK, "no red ball in the known world"),
    ("go to the door", CORRIDOR, "ambiguous: doors of 4 colours fit"),
    ("open the door", CORRIDOR, "ambiguous: doors of 2 colours fit (the blue door (closed), the red door (closed))"),
    ("unlock the door", CORRIDOR, "the purple door is locked; the agent must carry the purple key"),
    ("open the green door", UNLOCK, "must carry the green key"),
    ("open the yellow door", DOORKEY_OPEN, "the yellow door is already open"),
    ("close the blue door", CORRIDOR, "the blue door is already closed"),
    ("drop the key", UNLOCK, "carries nothing"),
    ("drop the ball", UNLOCK_CARRYING, "carries the green key, not a ball"),
    ("pick up the key", UNLOCK_CARRYING, "already carries the green key"),
    ('"pick up the purple box"', UNLOCK_CARRYING, "drop it first"),
    ("go to the room with the key", CORRIDOR, "names no object"),
    ("open the door I carry the key for", CORRIDOR, "carries no key"),
    ("go to the locked door", PARTIAL, "no door matching that description"),
]


@pytest.mark.parametrize(("text", "world", "reason"), REJECTED, ids=[r[0] or "blank" for r in REJECTED])
def test_language_model_phrasings_rejected(text, world, reason: str) -> None:
    with pytest.raises(SubgoalParseError) as err:
        parse_subgoal(text, world)
    assert reason in err.value.reason
    assert err.value.text == text


def test_at_least_forty_phrasings() -> None:
    assert len(ACCEPTED) + len(REJECTED) >= 40


def test_parse_does_not_change_existing_mission_parser() -> None:
    assert parse_mission("open the door").target == ObjectRef(type="door")
    assert parse_mission("pick up the grey ball.").target == ObjectRef(type="ball", color="grey")


def test_overlong_text_rejected() -> None:
    with pytest.raises(SubgoalParseError, match="too long"):
        parse_subgoal("go to the red key " * 100)


# ---- real envs through the trainer's WorldState -------------------------------------------------

gym = pytest.importorskip("gymnasium")
pytest.importorskip("minigrid")
world_mod = pytest.importorskip("lgrl_trainer.grounding.world")


def _env_world(env_id: str, seed: int, observability: str = "full"):
    env = gym.make(env_id)
    obs, _ = env.reset(seed=seed)
    seen = None
    if observability == "partial":
        seen = world_mod.SeenMap()
        seen.reset(env, obs["image"])
    return world_mod.world_state(env, observability, seen)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_key_corridor_full(seed: int) -> None:
    w = _env_world("MiniGrid-KeyCorridorS3R1-v0", seed)
    target = parse_mission(w.mission).target
    assert parse_subgoal("pick up the ball", w).object == target
    locked = [o for o in w.objects if o.type == "door" and o.state == "locked"]
    assert len(locked) == 1
    key = parse_subgoal("get the key", w)
    assert key.object == ObjectRef(type="key", color=locked[0].color)
    with pytest.raises(SubgoalParseError, match="must carry"):
        parse_subgoal("unlock the locked door", w)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_unlock_pickup_partial(seed: int) -> None:
    w = _env_world("MiniGrid-UnlockPickup-v0", seed, "partial")
    target = parse_mission(w.mission).target
    search = parse_subgoal("explore to find the box", w)
    assert search.verb == "search" and search.object.type == "box"
    assert search.object.color in (None, target.color)
    if not any(o.type == "box" for o in w.objects):
        with pytest.raises(SubgoalParseError, match="search for it first"):
            parse_subgoal(f"go to the {target.color} box", w)


def test_unlock_pickup_full_seed0() -> None:
    w = _env_world("MiniGrid-UnlockPickup-v0", 0)
    assert parse_subgoal("grab the key", w).text == "pick up the green key"
    assert parse_subgoal("pick up the box", w).text == "pick up the purple box"
    assert parse_subgoal("go to the locked door", w).text == "go to the green door"


LATER_STEPS = [
    # A plan made at the start of UnlockPickup: every step is valid later, only the first now.
    ("pick up the green key", UNLOCK, "pick up the green key"),
    ("open the green door", UNLOCK, "open the green door"),
    ("drop the key", UNLOCK, "drop the green key"),
    ("pick up the box", UNLOCK, "pick up the purple box"),
    ("pick up the green key", UNLOCK_CARRYING, "pick up the green key"),
    ("drop the green key", UNLOCK_CARRYING, "drop the green key"),
    ("open the yellow door", DOORKEY_OPEN, "open the yellow door"),
]


@pytest.mark.parametrize(("text", "world", "expected"), LATER_STEPS)
def test_later_plan_steps_skip_what_the_world_allows_now(text, world, expected: str) -> None:
    assert parse_subgoal(text, world, now=False).text == expected


@pytest.mark.parametrize(
    ("text", "world", "reason"),
    [
        ("pick up the purple ball", UNLOCK, "no purple ball"),
        ("go to the door", CORRIDOR, "ambiguous"),
        ("drop it", UNLOCK, "say which object"),
        ("open the lava", UNLOCK, "only doors and boxes"),
    ],
)
def test_later_plan_steps_still_need_the_object(text, world, reason: str) -> None:
    with pytest.raises(SubgoalParseError, match=reason):
        parse_subgoal(text, world, now=False)


def test_now_rejects_what_later_accepts() -> None:
    for text in ("open the green door", "drop the key"):
        with pytest.raises(SubgoalParseError):
            parse_subgoal(text, UNLOCK)
