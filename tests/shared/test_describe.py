"""EnvDescription: golden texts, egocentric positions, the word limit, determinism."""

from __future__ import annotations

import random

import pytest
from worldbuild import CORRIDOR, DOORKEY_OPEN, obj, world

from lgrl_shared.describe import MAX_LISTED, describe, relative, relative_phrase

HEAD = "Positions are steps ahead/behind and left/right of you."


@pytest.mark.parametrize(
    ("facing", "pos", "expected"),
    [
        ("north", (3, 1), (2, 0)),
        ("north", (5, 3), (0, 2)),
        ("east", (5, 4), (2, 1)),
        ("south", (2, 3), (0, 1)),
        ("south", (3, 1), (-2, 0)),
        ("west", (1, 2), (2, 1)),
        ("west", (3, 3), (0, 0)),
    ],
)
def test_relative_position(facing: str, pos: tuple[int, int], expected: tuple[int, int]) -> None:
    w = world([], agent=(3, 3), facing=facing)
    assert relative(w, pos) == expected


@pytest.mark.parametrize(
    ("ahead", "right", "text"),
    [(2, -3, "2 ahead, 3 left"), (-1, 0, "1 behind"), (0, 4, "4 right"), (0, 0, "where you stand")],
)
def test_relative_phrase(ahead: int, right: int, text: str) -> None:
    assert relative_phrase(ahead, right) == text


HAND_GOLDENS = [
    (
        CORRIDOR,
        "You are at (4, 2) facing east, carrying nothing. " + HEAD + " Doors: red (closed) 1 ahead, 1 left; "
        "blue (closed) 1 ahead, 2 right; purple (locked) 3 ahead; grey (open) 2 behind, 3 right; "
        "red (closed) 5 ahead, 2 right. Key: purple 3 behind, 1 left. Ball: yellow 4 ahead, 1 right. "
        "Locked door: purple. The whole 11x6 grid is known.",
    ),
    (
        DOORKEY_OPEN,
        "You are at (2, 2) facing east, carrying the yellow key. " + HEAD + " Door: yellow (open) 2 ahead. "
        "Goal: 4 ahead, 3 right. The whole 8x8 grid is known.",
    ),
    (
        world([obj("door", "red", (3, 3), "open"), obj("goal", None, (3, 1))], carrying=("key", "red")),
        "You are at (3, 3) facing north, carrying the red key. " + HEAD + " Door: red (open) where you stand. "
        "Goal: 2 ahead. The whole 11x6 grid is known.",
    ),
    (
        world([], observability="partial", cells=["?" * 11] * 6),
        "You are at (3, 3) facing north, carrying nothing. " + HEAD + " No objects seen yet. "
        "Seen 0% of the 11x6 grid; the rest is unexplored.",
    ),
]


@pytest.mark.parametrize(("w", "expected"), HAND_GOLDENS)
def test_hand_built_goldens(w, expected: str) -> None:
    assert describe(w) == expected


def test_many_objects_are_capped_and_lava_summarised() -> None:
    doors = [obj("door", "red" if x % 2 else "blue", (x, y), "closed") for x in range(1, 10) for y in (1, 4)]
    lava = [obj("lava", None, (10, y)) for y in range(1, 5)]
    w = world(doors + lava, agent=(5, 2), facing="west", carrying=("ball", "blue"), observability="partial")
    text = describe(w)
    assert text.count("(closed)") == MAX_LISTED
    assert f"And {len(doors) - MAX_LISTED} doors farther away." in text
    assert "Lava: 4 cells, nearest 5 behind." in text
    assert "carrying the blue ball" in text
    assert text.endswith("Only part of the 11x6 grid has been seen; the rest is unexplored.")
    assert "wall" not in text


def test_order_of_objects_does_not_matter() -> None:
    objects = list(CORRIDOR.objects)
    for seed in range(5):
        random.Random(seed).shuffle(objects)
        assert describe(CORRIDOR.model_copy(update={"objects": objects})) == describe(CORRIDOR)


# ---- real envs ------------------------------------------------------------------------------------

gym = pytest.importorskip("gymnasium")
pytest.importorskip("minigrid")
world_mod = pytest.importorskip("lgrl_trainer.grounding.world")


def _env_world(env_id: str, seed: int, observability: str):
    env = gym.make(env_id)
    obs, _ = env.reset(seed=seed)
    seen = None
    if observability == "partial":
        seen = world_mod.SeenMap()
        seen.reset(env, obs["image"])
    return world_mod.world_state(env, observability, seen)


ENV_GOLDENS = [
    (
        "MiniGrid-UnlockPickup-v0", 0, "full",
        "You are at (3, 3) facing north, carrying nothing. " + HEAD + " Key: green 1 right. Door: green (locked) "
        "1 behind, 2 right. Box: purple 2 ahead, 5 right. Locked door: green. The whole 11x6 grid is known.",
    ),
    (
        "MiniGrid-UnlockPickup-v0", 0, "partial",
        "You are at (3, 3) facing north, carrying nothing. " + HEAD + " Key: green 1 right. "
        "Seen 36% of the 11x6 grid; the rest is unexplored.",
    ),
    (
        "MiniGrid-UnlockPickup-v0", 1, "full",
        "You are at (4, 1) facing south, carrying nothing. " + HEAD + " Key: yellow 2 right. Box: purple 2 left. "
        "Door: yellow (locked) 1 ahead, 1 left. Locked door: yellow. The whole 11x6 grid is known.",
    ),
    (
        "MiniGrid-DoorKey-8x8-v0", 0, "full",
        "You are at (3, 4) facing south, carrying nothing. " + HEAD + " Key: yellow 1 ahead, 1 left. "
        "Door: yellow (locked) 2 behind, 2 left. Goal: 2 ahead, 3 left. Locked door: yellow. "
        "The whole 8x8 grid is known.",
    ),
    (
        "MiniGrid-KeyCorridorS3R1-v0", 0, "full",
        "You are at (3, 1) facing south, carrying nothing. " + HEAD + " Doors: blue (closed) 1 right; "
        "yellow (locked) 1 left. Key: yellow 2 right. Ball: purple 2 left. Locked door: yellow. "
        "The whole 7x3 grid is known.",
    ),
    (
        "MiniGrid-KeyCorridorS3R1-v0", 0, "partial",
        "You are at (3, 1) facing south, carrying nothing. " + HEAD + " Doors: blue (closed) 1 right; "
        "yellow (locked) 1 left. Locked door: yellow. Seen 29% of the 7x3 grid; the rest is unexplored.",
    ),
]


@pytest.mark.parametrize(("env_id", "seed", "observability", "expected"), ENV_GOLDENS)
def test_env_goldens(env_id: str, seed: int, observability: str, expected: str) -> None:
    assert describe(_env_world(env_id, seed, observability)) == expected


@pytest.mark.parametrize("observability", ["full", "partial"])
def test_word_limit_on_key_corridor_s6r3(observability: str) -> None:
    counts = [len(describe(_env_world("MiniGrid-KeyCorridorS6R3-v0", s, observability)).split()) for s in range(40)]
    assert max(counts) <= 120


def test_deterministic_across_calls() -> None:
    a = describe(_env_world("MiniGrid-KeyCorridorS4R3-v0", 7, "full"))
    b = describe(_env_world("MiniGrid-KeyCorridorS4R3-v0", 7, "full"))
    assert a == b
