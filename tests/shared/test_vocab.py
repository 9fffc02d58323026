"""The fixed vocabulary: coverage of the missions and the grammar, ids, encoding."""

from __future__ import annotations

import pytest

from lgrl_shared.grammar import COLORED_TYPES, VERB_OBJECT_TYPES, canonical_text
from lgrl_shared.schemas import COLORS, OBJECT_TYPES, VERBS, ObjectRef
from lgrl_shared.vocab import PAD_ID, UNK_ID, VOCAB, VOCAB_VERSION, WORDS, Vocabulary, tokenize
from lgrl_trainer.rl.config import GROUNDING_ENVS

MISSION_ENVS = sorted({*GROUNDING_ENVS, "MiniGrid-DoorKey-5x5-v0"})


# The two biggest KeyCorridors draw their missions with the same code as S3R3 and S4R3 (1000 seeds
# each) and reset slowly: 300 seeds keep the suite fast.
SEEDS = {"MiniGrid-KeyCorridorS5R3-v0": 300, "MiniGrid-KeyCorridorS6R3-v0": 300}


@pytest.mark.parametrize("env_id", MISSION_ENVS)
def test_covers_every_mission_over_1000_seeds(env_id: str) -> None:
    gym = pytest.importorskip("gymnasium")
    pytest.importorskip("minigrid")
    env = gym.make(env_id)
    missions = set()
    for seed in range(SEEDS.get(env_id, 1000)):
        env.reset(seed=seed)
        missions.add(env.unwrapped.mission)
    env.close()
    unknown = {m: VOCAB.unknown_words(m) for m in missions if VOCAB.unknown_words(m)}
    assert not unknown
    assert all(UNK_ID not in VOCAB.encode(m) for m in missions)


def test_covers_every_canonical_subgoal() -> None:
    target = ObjectRef(type="box", color="red", loc="behind")
    texts = [
        canonical_text(verb, ObjectRef(type=t, color=c, loc=loc), target if verb == "put_next" else None)
        for verb in VERBS
        for t in OBJECT_TYPES
        for c in ((*COLORS, None) if t in COLORED_TYPES else (None,))
        for loc in (None, "front", "behind", "left", "right")
    ]
    assert len(texts) == len(VERBS) * (4 * 7 + 3) * 5
    assert all(not VOCAB.unknown_words(t) for t in texts)
    assert {t for v in VERBS for t in VERB_OBJECT_TYPES[v]} <= set(WORDS)


@pytest.mark.parametrize(
    "mission",
    [
        "put the red ball next to the blue box",
        "open the door on your left, then go to the grey key",
        "pick up a key after you open the yellow door",
        "go to the box in front of you and pick up the ball behind you",
        "get to the green goal square",
        "avoid the lava and get to the green goal square",
        "traverse the rooms to get to the goal",
        "go to the matching object at the end of the hallway",
        "get the red key from the blue room, unlock the green door and go to the goal",
    ],
)
def test_covers_common_babyai_and_minigrid_missions(mission: str) -> None:
    assert VOCAB.unknown_words(mission) == []


def test_ids_are_fixed() -> None:
    # Changing WORDS changes every checkpoint's meaning: append only, and bump the version.
    assert VOCAB.version == VOCAB_VERSION == "lgrl-vocab-v1"
    assert (PAD_ID, UNK_ID) == (0, 1)
    assert VOCAB.words[:4] == ("<pad>", "<unk>", "go", "to")
    assert len(VOCAB) == len(WORDS) + 2 == 70
    assert VOCAB.fingerprint == "ce83c2ca599c8ddb"


@pytest.mark.parametrize(
    ("text", "tokens"),
    [
        ("Pick up the purple key.", ["pick", "up", "the", "purple", "key"]),
        ("go to the RED door, then stop!", ["go", "to", "the", "red", "door", "then", "stop"]),
        ("don't   go\tthere", ["dont", "go", "there"]),
        ("it’s the key's door", ["its", "the", "keys", "door"]),
        ("", []),
        ("...", []),
    ],
)
def test_tokenize(text: str, tokens: list[str]) -> None:
    assert tokenize(text) == tokens


def test_encode_decode() -> None:
    ids = VOCAB.encode("go to the red door")
    assert ids == [2, 3, 11, 14, 24]
    assert VOCAB.decode(ids) == "go to the red door"
    assert VOCAB.encode("fly to the moon") == [UNK_ID, 3, 11, UNK_ID]
    assert VOCAB.decode(VOCAB.encode("fly to the moon")) == "<unk> to the <unk>"


def test_encode_max_len_and_pad() -> None:
    assert VOCAB.encode("pick up the purple key", max_len=3) == [4, 5, 11]
    assert VOCAB.encode("go to", max_len=4, pad=True) == [2, 3, PAD_ID, PAD_ID]
    assert VOCAB.encode("pick up the purple key", max_len=3, pad=True) == [4, 5, 11]
    assert VOCAB.encode("anything", max_len=0) == []
    assert VOCAB.decode([2, 3, PAD_ID, PAD_ID]) == "go to"
    with pytest.raises(ValueError, match="needs max_len"):
        VOCAB.encode("go", pad=True)
    with pytest.raises(ValueError, match=">= 0"):
        VOCAB.encode("go", max_len=-1)


def test_encode_cache_returns_fresh_lists() -> None:
    first = VOCAB.encode("open the blue door")
    first.append(99)
    assert VOCAB.encode("open the blue door") == [7, 11, 16, 24]


def test_decode_rejects_unknown_ids() -> None:
    with pytest.raises(ValueError, match="outside the vocabulary"):
        VOCAB.decode([len(VOCAB)])
    with pytest.raises(ValueError, match="outside the vocabulary"):
        VOCAB.decode([-1])


@pytest.mark.parametrize("words", [["go", "go"], ["<pad>"], ["Go"], ["two words"]])
def test_bad_word_lists_rejected(words: list[str]) -> None:
    with pytest.raises(ValueError, match="vocabulary word"):
        Vocabulary(words, "test")


def test_encode_is_fast() -> None:
    import time

    texts = [f"pick up the purple key {c}" for c in COLORS]
    start = time.perf_counter()
    for _ in range(20_000):
        for t in texts:
            VOCAB.encode(t)
    per_call_us = (time.perf_counter() - start) / (20_000 * len(texts)) * 1e6
    assert per_call_us < 20
