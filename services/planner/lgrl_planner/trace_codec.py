"""How a decision is laid out in a trace store, so that what repeats is stored once (both stores).

A decision's record splits in three:
- summary columns (the filters and the figures: run, episode, env, step, backend, hit, ...);
- its context, keyed by the decision's cache key: the world less its step counters and the
  rendered description. The cache key hashes exactly these (and the history, the mission and the
  backend), so every decision under one key has the same context: the decision that computed an
  answer and every cache hit on it (whose `source_trace_id` points at that decision) share one
  stored copy, and so do the same situation's decisions in other episodes and runs;
- its body: the rest (parsed subgoal, plan, validation, attempts, prompt, completion, ...), and
  `max_steps` of the world, as compressed JSON.

Compression: zlib with a preset dictionary of the JSON a decision is made of (field names, the
vocabulary, the describe() phrases), which matters for texts of a few hundred bytes, where plain
zlib finds little to reuse. A stored value starts with its format tag (b"z1"); a value stored
as text is a row of the first layout (JSON as it is, world and description inline), which the
stores still read. The dictionary below is part of the z1 format: changing it needs a new tag.

A trace read back is the same Trace as before the split: the world is reassembled with the
decision's own step and max_steps, in WorldState's field order.
"""

from __future__ import annotations

import json
import zlib
from collections.abc import Mapping
from typing import Any

from lgrl_shared.schemas import WorldState

TAG = b"z1"
_LEVEL = 6
# The z1 preset dictionary. zlib finds matches nearest the end first: the most common text last.
_DICTIONARY = "".join((
    "BabyAI-GoToObj-v0MiniGrid-KeyCorridorS3R3-v0MiniGrid-KeyCorridorS6R3-v0MiniGrid-GoToObject-6x6-N2-v0",
    "MiniGrid-GoToDoor-5x5-v0MiniGrid-DoorKey-8x8-v0MiniGrid-BlockedUnlockPickup-v0MiniGrid-Unlock-v0",
    "And 2 keys, 2 balls, 2 boxes, 3 doors farther away. Ball: Goal: Lava: Wall: ",
    "Only part of the 7x7 grid has been seen; the rest is unexplored. Seen 40% of the 22x22 grid; ",
    '"type":"lava","type":"goal","type":"wall","color":"grey","color":"yellow","color":"blue","color":"red",',
    '"verb":"close","verb":"search","verb":"go_to","verb":"drop","text":"go to the ","text":"search for the ',
    '"error":"no plan","validation":"the text ","errors":["rule: ","fallbacks":["noisy-rule"],"model":"',
    '"prompt":"You are an agent in a grid world.","raw_completion":"Subgoal: ","reasoning":"',
    '"state":"closed","state":"open","state":"locked","dir":"west","dir":"south","dir":"east","dir":"north",',
    '"observability":"partial","observability":"full","agent":{"pos":[1,1],"carrying":{"type":"key","color":"',
    '"cells":["#######","#.....#","###########","#....#....#","#....D....#","#...K#..B.#"]',
    '"objects":[{"type":"box","color":"purple","pos":[8,1],"state":null,"visible":false},',
    '{"type":"key","color":"green","pos":[4,3],"state":null,"visible":true},',
    '{"type":"door","color":"green","pos":[5,4],"state":"locked","visible":false}],',
    '{"env_id":"MiniGrid-UnlockPickup-v0","mission":"pick up the purple box","observability":"full",',
    '"width":11,"height":6,"agent":{"pos":[3,3],"dir":"north","carrying":null},',
    "You are at (3, 3) facing north, carrying nothing. Positions are steps ahead/behind and left/right of you. ",
    "Key: green 1 right. Door: green (locked) 1 behind, 2 right. Box: purple 2 ahead, 5 right. ",
    "Locked door: green. The whole 11x6 grid is known.",
    '{"max_steps":288,"prompt":null,"raw_completion":null,"reasoning":null,',
    '"parsed_subgoal":{"verb":"pick_up","object":{"type":"key","color":"green"},"text":"pick up the green key"},',
    '"plan":[{"verb":"pick_up","object":{"type":"key","color":"green"},"text":"pick up the green key"},',
    '{"verb":"open","object":{"type":"door","color":"green"},"text":"open the green door"},',
    '{"verb":"drop","object":{"type":"key","color":"green"},"text":"drop the green key"},',
    '{"verb":"pick_up","object":{"type":"box","color":"purple"},"text":"pick up the purple box"}],',
    '"validation":"ok","errors":[],"fallbacks":[],"attempts":[{"backend":"rule","model":null,"ok":true,',
    '"error":null,"status":null,"prompt":null,"raw_completion":null,"reasoning":null,"prompt_tokens":0,',
    '"completion_tokens":0,"retries":0,"errors":[]}],"source_trace_id":null,"request_id":null}',
)).encode()

# What moves out of a body into its context (and, for the key, into a column).
CONTEXT_FIELDS = ("world", "description")


def pack(text: str) -> bytes:
    """Compressed, tagged bytes of a JSON text."""
    out = zlib.compressobj(_LEVEL, zlib.DEFLATED, 15, 9, zlib.Z_DEFAULT_STRATEGY, _DICTIONARY)
    return TAG + out.compress(text.encode()) + out.flush()


def unpack(value: bytes | memoryview | str) -> str:
    """The JSON text of a stored value: a z1 value decompressed, a first-layout text as it is."""
    if isinstance(value, str):
        return value
    data = bytes(value)
    if not data.startswith(TAG):
        raise ValueError(f"stored trace value with unknown format tag {data[:2]!r}")
    inflate = zlib.decompressobj(15, _DICTIONARY)
    return (inflate.decompress(data[len(TAG):]) + inflate.flush()).decode()


def context_json(planned_world: str, description: str) -> str:
    """The context text of a decision: its world less the step counters, and its description."""
    return '{"world":' + planned_world + ',"description":' + json.dumps(description, ensure_ascii=False) + "}"


_WORLD_ORDER = tuple(WorldState.model_fields)


def join(data: dict[str, Any], context: bytes | memoryview | str | None) -> dict[str, Any]:
    """Fill a body's fields (`data`: columns and unpacked body) with its context, as one Trace's
    fields; a first-layout body (world inline, no context) is returned as it is."""
    if context is None:
        return data
    shared: Mapping[str, Any] = json.loads(unpack(context))
    world = dict(shared["world"])
    world["step"] = data["step"]
    world["max_steps"] = data.pop("max_steps", None)
    data["world"] = {k: world[k] for k in _WORLD_ORDER if k in world} | {k: v for k, v in world.items() if k not in _WORLD_ORDER}
    data["description"] = shared["description"]
    return data


class KnownContexts:
    """The contexts a writer has stored lately (bounded, oldest forgotten first), so that it packs
    and writes each once; one it stored more than `renew_s` ago is written again, which renews its
    ts, so retention (which drops only old unreferenced contexts) never drops one still in use."""

    def __init__(self, max_entries: int = 50_000, renew_s: float = 600.0) -> None:
        self.max_entries = max_entries
        self.renew_s = renew_s
        self._seen: dict[str, float] = {}

    def needed(self, key: str, now: float) -> bool:
        seen = self._seen.get(key)
        return seen is None or now - seen > self.renew_s

    def stored(self, keys: list[str], now: float) -> None:
        for key in keys:
            self._seen.pop(key, None)
            self._seen[key] = now  # dicts keep insertion order: the first key is the oldest
        while len(self._seen) > self.max_entries:
            del self._seen[next(iter(self._seen))]

    def forget(self) -> None:
        """After retention dropped contexts: store every context again on its next use."""
        self._seen.clear()
