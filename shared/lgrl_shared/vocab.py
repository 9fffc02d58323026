"""The fixed vocabulary of the policy's text input (mission + " " + subgoal tokens).

The word list is committed here, not learned from rollouts, so ids never depend on which envs or
seeds a run happened to see, and every worker and checkpoint agrees on them. Id 0 is padding,
id 1 the unknown word, then WORDS in order. A new version only appends to WORDS: ids of the old
words stay valid, and a checkpoint records VOCAB_VERSION and `fingerprint` to check against.

Coverage: every word of the canonical subgoal grammar (lgrl_shared.grammar), of the missions of
GoToDoor, GoToObject, BabyAI-GoToObj, KeyCorridor, UnlockPickup, BlockedUnlockPickup, DoorKey
and Unlock (tested over seeds 0-999), and of the other common Minigrid and BabyAI missions.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Iterable, Sequence
from functools import lru_cache

VOCAB_VERSION = "lgrl-vocab-v1"
PAD_TOKEN = "<pad>"
UNK_TOKEN = "<unk>"
PAD_ID = 0
UNK_ID = 1

WORDS: tuple[str, ...] = (
    # subgoal grammar
    "go", "to", "pick", "up", "drop", "open", "close", "search", "for", "the", "a", "an",
    # colours (Minigrid's six, and the other spelling of grey)
    "red", "green", "blue", "purple", "yellow", "grey", "gray",
    # object types
    "key", "ball", "box", "door", "goal", "lava", "wall", "keys", "balls", "boxes", "doors",
    # missions of the envs LGRL trains and evaluates on
    "use", "and", "then", "get",
    # BabyAI missions
    "put", "next", "in", "front", "of", "behind", "on", "your", "left", "right", "after", "you",
    "object", "locked", "closed", "unlock", "it",
    # other Minigrid missions
    "square", "reach", "avoid", "find", "opening", "traverse", "room", "rooms", "maze", "fetch",
    "must", "from", "near", "matching", "at", "end", "hallway",
)

_APOSTROPHE_RE = re.compile(r"['’]")
_PUNCT_RE = re.compile(r"[^a-z0-9\s]+")


def tokenize(text: str) -> list[str]:
    """Lower-case words of `text`; punctuation is dropped ("don't" -> "dont", "door," -> "door")."""
    return _PUNCT_RE.sub(" ", _APOSTROPHE_RE.sub("", text.lower())).split()


class Vocabulary:
    """Word <-> id map with PAD_ID 0 and UNK_ID 1; encoding never raises on an unknown word."""

    def __init__(self, words: Sequence[str], version: str, cache_size: int = 4096) -> None:
        specials = (PAD_TOKEN, UNK_TOKEN)
        seen: set[str] = set()
        for w in words:
            if w in specials or w in seen or tokenize(w) != [w]:
                raise ValueError(f"vocabulary word {w!r} is a duplicate, a special token or not one lower-case token")
            seen.add(w)
        self.version = version
        self._words: tuple[str, ...] = specials + tuple(words)
        self._ids: dict[str, int] = {w: i for i, w in enumerate(self._words)}
        # A per-instance cache (not a method decorator), so the instance is not kept alive by it.
        self._encode_cached = lru_cache(maxsize=cache_size)(self._encode_tuple)

    @property
    def words(self) -> tuple[str, ...]:
        """All tokens in id order, the two special tokens first."""
        return self._words

    @property
    def fingerprint(self) -> str:
        """Short hash of the word list: equal fingerprints mean equal ids."""
        return self.prefix_fingerprint(len(self._words))

    def prefix_fingerprint(self, size: int) -> str:
        """The fingerprint the first `size` tokens had as a vocabulary of their own: how a
        checkpoint of an older, shorter version (ids are only ever appended) is recognised."""
        return hashlib.sha256("\n".join(self._words[:size]).encode()).hexdigest()[:16]

    def __len__(self) -> int:
        return len(self._words)

    def __contains__(self, word: object) -> bool:
        return word in self._ids

    def id_of(self, word: str) -> int:
        return self._ids.get(word, UNK_ID)

    def _encode_tuple(self, text: str) -> tuple[int, ...]:
        ids = self._ids
        return tuple(ids.get(w, UNK_ID) for w in tokenize(text))

    def encode(self, text: str, max_len: int | None = None, pad: bool = False) -> list[int]:
        """Ids of the words of `text` (UNK_ID for unknown ones), cut to `max_len`; with `pad`,
        right-padded with PAD_ID to exactly `max_len`. Cached on the text: a fresh list each call."""
        ids = self._encode_cached(text)
        if max_len is None:
            if pad:
                raise ValueError("pad=True needs max_len")
            return list(ids)
        if max_len < 0:
            raise ValueError(f"max_len must be >= 0, got {max_len}")
        out = list(ids[:max_len])
        if pad:
            out.extend([PAD_ID] * (max_len - len(out)))
        return out

    def decode(self, ids: Iterable[int]) -> str:
        """The words of `ids`, padding skipped; raises ValueError for an id outside the vocabulary."""
        out: list[str] = []
        for i in ids:
            i = int(i)
            if not 0 <= i < len(self._words):
                raise ValueError(f"id {i} is outside the vocabulary (0..{len(self._words) - 1}, {self.version})")
            if i != PAD_ID:
                out.append(self._words[i])
        return " ".join(out)

    def unknown_words(self, text: str) -> list[str]:
        """Words of `text` that would encode as UNK_ID, in order; for coverage checks and logs."""
        return [w for w in tokenize(text) if w not in self._ids]


VOCAB = Vocabulary(WORDS, VOCAB_VERSION)
"""The vocabulary every worker and checkpoint uses."""
