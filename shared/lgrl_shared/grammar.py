"""The subgoal grammar: canonical text of every subgoal, and the parser of what an LLM writes.

Canonical forms (the only text the policy is trained on):
    go_to    -> "go to the {colour} {type}"
    pick_up  -> "pick up the {colour} {type}"
    drop     -> "drop the {colour} {type}"
    open     -> "open the {colour} {type}"          (doors; a box is opened to free its content)
    close    -> "close the {colour} {type}"
    search   -> "search for the {colour} {type}"
    put_next -> "put the {colour} {type} next to the {colour} {type}"
The colour is left out for types that have none (goal, lava, wall), or when it is unknown. An
object with BabyAI's location qualifier ends with it: "pick up the ball in front of you", "open
the red door on your left", "go to the key behind you" (see lgrl_shared.locations).

The missions themselves are read by lgrl_shared.missions (parse_mission is re-exported here).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, replace

from lgrl_shared.locations import at_location, start_room
from lgrl_shared.missions import Mission, UnsupportedMission, location_phrase, parse_mission
from lgrl_shared.schemas import COLORS, ObjectRef, Subgoal, WorldObject, WorldState

__all__ = ["Mission", "UnsupportedMission", "parse_mission"]

VERB_PHRASES: dict[str, str] = {
    "go_to": "go to",
    "pick_up": "pick up",
    "drop": "drop",
    "open": "open",
    "close": "close",
    "search": "search for",
    "put_next": "put",
}


class SubgoalParseError(ValueError):
    """A text that is not a subgoal, or one that does not fit the world; `reason` says why."""

    def __init__(self, text: str, reason: str) -> None:
        super().__init__(f"cannot use subgoal {text!r}: {reason}")
        self.text = text
        self.reason = reason


def object_phrase(obj: ObjectRef) -> str:
    base = f"the {obj.color} {obj.type}" if obj.color else f"the {obj.type}"
    return base + location_phrase(obj.loc)


def canonical_text(verb: str, obj: ObjectRef, target: ObjectRef | None = None) -> str:
    if verb not in VERB_PHRASES:
        raise SubgoalParseError(verb, f"unknown verb; use one of {', '.join(VERB_PHRASES)}")
    if verb == "put_next":
        if target is None:
            raise SubgoalParseError(verb, "put_next needs the object to put the first one next to")
        return f"put {object_phrase(obj)} next to {object_phrase(target)}"
    return f"{VERB_PHRASES[verb]} {object_phrase(obj)}"


def make_subgoal(
    verb: str, obj_type: str, color: str | None = None, loc: str | None = None, target: ObjectRef | None = None
) -> Subgoal:
    """A Subgoal with its canonical text."""
    obj = ObjectRef(type=obj_type, color=color, loc=loc)
    return Subgoal(verb=verb, object=obj, target=target, text=canonical_text(verb, obj, target))


def subgoal_of(verb: str, obj: ObjectRef, target: ObjectRef | None = None) -> Subgoal:
    """make_subgoal for an ObjectRef."""
    return Subgoal(verb=verb, object=obj, target=target, text=canonical_text(verb, obj, target))


# ---------------------------------------------------------------------------------------------
# Parsing what a language model writes.
#
# The parser reads the first verb phrase that names an object: "carefully go to the green ball
# now" -> go_to green ball. It is a small hand-written reader over word tokens, not a regex per
# phrasing, so that extra words, labels ("Subgoal:", "**Final subgoal:**") and synonyms cost
# nothing. With a WorldState it then resolves a missing colour and rejects what the world makes
# impossible, with a reason fit to quote back to the model.
#
# Decisions:
# - open takes doors and boxes; close takes doors only. Minigrid's toggle on a box replaces the box
#   by its contents (an empty box vanishes): that is how a key hidden in a box is freed (KeyInBox,
#   ObstructedMaze), so "open the box" is a subgoal, done when the box is gone.
# - "put X next to / near / beside Y" is put_next; a location after an object ("in front of you",
#   "behind you", "on your left/right") is BabyAI's, relative to the agent's starting pose.
# - Minigrid holds one object: pick_up is rejected while the agent carries something, drop
#   needs the carried object, and a locked door opens only while its key is carried.
# - Under partial observability `search` may name an object not seen yet; the other verbs need
#   an object of the known world.
# - A missing colour is filled in only when the known candidates have exactly one colour.
# ---------------------------------------------------------------------------------------------

PICKABLE_TYPES: tuple[str, ...] = ("key", "ball", "box")
TARGET_TYPES: tuple[str, ...] = ("key", "ball", "box", "door", "goal")
VERB_OBJECT_TYPES: dict[str, tuple[str, ...]] = {
    "go_to": TARGET_TYPES,
    "pick_up": PICKABLE_TYPES,
    "drop": PICKABLE_TYPES,
    "open": ("door", "box"),
    "close": ("door",),
    "search": TARGET_TYPES,
    "put_next": PICKABLE_TYPES,
}
"""The object types each verb can take; any other pair is rejected even without a world."""

COLORED_TYPES: frozenset[str] = frozenset({"key", "ball", "box", "door"})

# Word sequences that name a verb, longest first at each position. "get" alone is pick_up,
# "get to" is go_to; particles ("to", "for", "up") after a verb are skipped as filler.
_VERB_SYNONYMS: dict[str, tuple[str, ...]] = {
    "pick_up": ("pick up", "pick", "pickup", "take", "grab", "get", "collect", "fetch", "retrieve",
                "obtain", "acquire", "lift"),
    "go_to": ("go", "walk", "move", "head", "navigate", "approach", "reach", "travel", "proceed",
              "return", "come", "run", "get to", "get close", "get near", "get next", "get in front"),
    "drop": ("drop", "put down", "put", "place", "release", "set down", "discard", "let go of"),
    "open": ("open", "unlock", "toggle"),
    "close": ("close", "shut"),
    "search": ("search", "find", "look for", "look around for", "locate", "explore", "seek", "scout",
               "hunt for", "discover"),
}
_VERB_TABLE: dict[tuple[str, ...], str] = {
    tuple(phrase.split()): verb for verb, phrases in _VERB_SYNONYMS.items() for phrase in phrases
}
_MAX_VERB_WORDS = max(len(p) for p in _VERB_TABLE)

_NOUNS: dict[str, str] = {
    "key": "key", "keys": "key",
    "ball": "ball", "balls": "ball", "sphere": "ball", "orb": "ball",
    "box": "box", "boxes": "box", "chest": "box", "crate": "box",
    "door": "door", "doors": "door", "doorway": "door",
    "goal": "goal", "goals": "goal",
    "lava": "lava",
    "wall": "wall", "walls": "wall",
}
# Words standing for "the object I carry"; meaningful for drop only.
_CARRIED_WORDS = frozenset({"it", "one", "object", "item", "thing", "what", "everything"})
_COLOR_WORDS: dict[str, str] = {c: c for c in COLORS} | {"gray": "grey", "violet": "purple"}
_STATE_WORDS: dict[str, frozenset[str]] = {
    "locked": frozenset({"locked"}),
    "unlocked": frozenset({"open", "closed"}),
    "open": frozenset({"open"}),
    "opened": frozenset({"open"}),
    "closed": frozenset({"closed", "locked"}),
    "shut": frozenset({"closed", "locked"}),
}
_NEAREST_WORDS = frozenset({"nearest", "closest", "nearby"})
# Words after which a door means "the door of the key I carry".
_CARRIED_KEY_WORDS = frozenset(
    {"carry", "carrying", "carried", "hold", "holding", "held", "have", "matching", "matches", "my"}
)
# Words that end an object phrase: a new clause or a place that is not an object.
_BARRIERS = frozenset({
    "and", "then", "or", "but", "so", "if", "with", "without", "which", "where", "while", "until",
    "before", "after", "because", "since", "from", "containing",
})
# Places that are not objects: "go to the room with the key" is not "go to the key" (for the other
# verbs they are filler: "search the room for the key").
_PLACES = frozenset({"room", "rooms", "area", "corridor", "hallway", "side", "corner", "middle", "center", "centre"})
_NEGATIONS = frozenset({"not", "dont", "never", "avoid", "without", "no"})

_MAX_PARSE_CHARS = 1000
_APOSTROPHE_RE = re.compile(r"['’]")
_MARKUP_RE = re.compile(r"[*_`#>\"“”‘]")
_LABEL_RE = re.compile(
    r"^\s*(?:[-+•\d.)\s]+)?(?:(?:final|next|current|new|chosen|proposed|my)\s+)*"
    r"(?:sub-?\s?goal|goal|answer|action|step|instruction|plan)\s*\d*\s*[:=\-–]\s*"
)
_WORD_RE = re.compile(r"[a-z0-9]+")


@dataclass(frozen=True)
class _Phrase:
    """One verb phrase as written, before the world is consulted."""

    verb: str
    obj_type: str | None  # None: "it" / "the object" (the carried object; drop only)
    color: str | None
    states: frozenset[str] | None = None  # door-state qualifier ("the locked door")
    nearest: bool = False
    carried_key_door: bool = False  # "the door I carry the key for"
    key_for_door: frozenset[str] | None = None  # door states of "the key for the locked door"
    unlock: bool = False  # the verb was "unlock": prefer a locked door
    loc: str | None = None  # BabyAI location after the noun ("in front of you")
    end: int = 0  # index of the word after the noun
    target: _Phrase | None = None  # put_next: the object the first goes next to


def _words(text: str) -> list[str]:
    norm = _MARKUP_RE.sub(" ", _APOSTROPHE_RE.sub("", text.lower()))  # "don't" -> "dont"
    for _ in range(3):  # "Final answer: Subgoal: ..." carries more than one label
        stripped = _LABEL_RE.sub("", norm, count=1)
        if stripped == norm:
            break
        norm = stripped
    return _WORD_RE.findall(norm)


def _verb_at(words: list[str], i: int) -> tuple[str, int] | None:
    """(verb, number of words) of the verb phrase starting at words[i], longest first."""
    for n in range(min(_MAX_VERB_WORDS, len(words) - i), 0, -1):
        verb = _VERB_TABLE.get(tuple(words[i : i + n]))
        if verb is not None:
            return verb, n
    return None


def _object_after(words: list[str], start: int, verb: str) -> _Phrase | None:
    """The object phrase of `verb` from words[start]; None when a clause ends before a noun."""
    color: str | None = None
    states: frozenset[str] | None = None
    nearest = False
    for j in range(start, len(words)):
        w = words[j]
        if w in _NOUNS:
            obj_type = _NOUNS[w]
            tail = words[j + 1 :]
            if color is None and tail and tail[0] in _COLOR_WORDS:  # "the key (yellow)"
                color = _COLOR_WORDS[tail[0]]
            hint = _door_hint(_clause(tail)) if obj_type == "key" and color is None else None
            if hint is not None and hint[0] is not None:  # a key opens the door of its own colour
                color = hint[0]
            door_states = hint[1] if hint is not None and hint[0] is None else None
            loc, used = _location_at(tail)
            return _Phrase(
                verb=verb,
                obj_type=obj_type,
                color=color,
                states=states,
                nearest=nearest,
                carried_key_door=obj_type == "door" and any(t in _CARRIED_KEY_WORDS for t in _clause(tail)),
                key_for_door=door_states,
                loc=loc,
                end=j + 1 + used,
            )
        if w in _COLOR_WORDS:
            color = _COLOR_WORDS[w]
        elif w in _STATE_WORDS:
            states = _STATE_WORDS[w]
        elif w in _NEAREST_WORDS:
            nearest = True
        elif w in _CARRIED_WORDS and verb == "drop":
            return _Phrase(verb=verb, obj_type=None, color=color)
        elif w in _BARRIERS or (verb == "go_to" and w in _PLACES) or _verb_at(words, j) is not None:
            return None
    return None


_LOCATION_WORDS: tuple[tuple[tuple[str, ...], str], ...] = (
    (("in", "front", "of", "you"), "front"),
    (("behind", "you"), "behind"),
    (("on", "your", "left"), "left"),
    (("to", "your", "left"), "left"),
    (("on", "your", "right"), "right"),
    (("to", "your", "right"), "right"),
)
_NEXT_TO_WORDS: tuple[tuple[str, ...], ...] = (("next", "to"), ("near",), ("beside",), ("adjacent", "to"), ("close", "to"))


def _location_at(tail: list[str]) -> tuple[str | None, int]:
    """(location, words used) of a location phrase opening `tail`; (None, 0) if there is none."""
    for phrase, loc in _LOCATION_WORDS:
        if tuple(tail[: len(phrase)]) == phrase:
            return loc, len(phrase)
    return None, 0


def _put_target(words: list[str], phrase: _Phrase) -> _Phrase | None:
    """The second object of "put X next to Y" after the first object's phrase, if there is one."""
    tail = words[phrase.end :]
    for rel in _NEXT_TO_WORDS:
        if tuple(tail[: len(rel)]) == rel:
            return _object_after(words, phrase.end + len(rel), "go_to")
    return None


def _clause(words: list[str]) -> list[str]:
    """`words` up to the first word that starts a new clause."""
    for i, w in enumerate(words):
        if w in ("and", "then", "but", "or"):
            return words[:i]
    return words


def _door_hint(tail: list[str]) -> tuple[str | None, frozenset[str] | None] | None:
    """(colour, states) of the door in "the key for/that opens the (red|locked) door", if any."""
    if "door" not in tail:
        return None
    color: str | None = None
    states: frozenset[str] | None = None
    for w in tail[: tail.index("door")]:
        if w in _COLOR_WORDS:
            color = _COLOR_WORDS[w]
        elif w in _STATE_WORDS:
            states = _STATE_WORDS[w]
    return (color, states) if color or states else None


def _read_phrase(text: str, words: list[str]) -> _Phrase:
    """The first verb phrase of `words` that names an object (negated verbs are skipped)."""
    saw_verb = False
    i = 0
    while i < len(words):
        hit = _verb_at(words, i)
        if hit is None:
            i += 1
            continue
        verb, n = hit
        negated = any(w in _NEGATIONS for w in words[max(0, i - 2) : i])
        saw_verb = True
        if not negated:
            phrase = _object_after(words, i + n, verb)
            if phrase is not None and verb == "drop" and phrase.obj_type is not None:
                target = _put_target(words, phrase)
                if target is not None:
                    return replace(phrase, verb="put_next", target=target)
            if phrase is not None:
                return replace(phrase, unlock=True) if words[i] == "unlock" else phrase
        i += n
    if not saw_verb:
        raise SubgoalParseError(
            text,
            "no action I can carry out; a subgoal is one of: go to / pick up / drop / open / close / "
            "search for, followed by an object such as 'the red key'",
        )
    raise SubgoalParseError(
        text, f"names no object I know; objects are {', '.join(TARGET_TYPES)} (with a colour: {', '.join(COLORS)})"
    )


def _check_pair(text: str, phrase: _Phrase) -> None:
    if phrase.obj_type is None:
        return
    allowed = VERB_OBJECT_TYPES[phrase.verb]
    if phrase.obj_type in allowed:
        return
    what = VERB_PHRASES[phrase.verb]
    if phrase.verb == "open":
        reason = f"only doors and boxes can be opened, not a {phrase.obj_type}"
    elif phrase.verb == "close":
        reason = f"only doors can be closed, not a {phrase.obj_type}"
        if phrase.obj_type == "box":
            reason += " (toggling a box in Minigrid replaces it with its contents)"
    elif phrase.verb in ("pick_up", "drop", "put_next"):
        reason = f"a {phrase.obj_type} cannot be picked up or dropped; only {', '.join(PICKABLE_TYPES)} can"
    else:
        reason = f"cannot {what} a {phrase.obj_type}; targets are {', '.join(allowed)}"
    raise SubgoalParseError(text, reason)


def _describe_obj(obj: ObjectRef | WorldObject) -> str:
    base = object_phrase(ObjectRef(type=obj.type, color=obj.color))
    state = getattr(obj, "state", None)
    return f"{base} ({state})" if state else base


def _named(obj_type: str, color: str | None) -> str:
    return f"{color} {obj_type}" if color else obj_type


def _resolve_drop(text: str, phrase: _Phrase, world: WorldState) -> ObjectRef:
    carried = world.agent.carrying
    if carried is None:
        raise SubgoalParseError(text, "the agent carries nothing, so there is nothing to drop")
    if phrase.obj_type is None:
        return carried
    if phrase.obj_type != carried.type or (phrase.color and phrase.color != carried.color):
        raise SubgoalParseError(
            text, f"the agent carries {object_phrase(carried)}, not a {_named(phrase.obj_type, phrase.color)}"
        )
    return carried


def _matches_carried(phrase: _Phrase, carried: ObjectRef) -> bool:
    return carried.type == phrase.obj_type and (phrase.color is None or phrase.color == carried.color)


def _candidates(text: str, phrase: _Phrase, world: WorldState, pool: list[WorldObject]) -> list[WorldObject]:
    """Objects of `pool` the phrase may mean, after its colour and qualifiers."""
    objs = [o for o in pool if o.type == phrase.obj_type]
    if phrase.obj_type not in COLORED_TYPES:
        return objs
    color = phrase.color
    carried = world.agent.carrying
    if phrase.carried_key_door and color is None:
        if carried is None or carried.type != "key":
            raise SubgoalParseError(text, "the agent carries no key, so no door matches it")
        color = carried.color
    if phrase.key_for_door is not None:  # "the key for the locked door": the locked doors' colour
        door_states = phrase.key_for_door
        colors = {o.color for o in world.objects if o.type == "door" and o.state in door_states}
        if len(colors) == 1:
            color = colors.pop()
    if color is not None:
        objs = [o for o in objs if o.color == color]
    if phrase.states is not None:
        objs = [o for o in objs if o.state in phrase.states]
    if phrase.loc is not None:
        room = start_room(world)
        objs = [o for o in objs if at_location(world, o.pos, phrase.loc, room)]
    return objs


def _pick_up_ready(text: str, phrase: _Phrase, world: WorldState) -> None:
    carried = world.agent.carrying
    if carried is None:
        return
    if _matches_carried(phrase, carried):
        raise SubgoalParseError(text, f"the agent already carries {object_phrase(carried)}")
    raise SubgoalParseError(
        text, f"the agent carries {object_phrase(carried)} and can hold only one object: drop it first"
    )


def _door_ready(
    text: str, phrase: _Phrase, named: list[WorldObject], world: WorldState, now: bool
) -> list[WorldObject]:
    """The doors of `named` that the phrase's verb can still act on; rejects (when `now`) if none can."""
    done = {"open": {"open"}, "close": {"closed", "locked"}}[phrase.verb]
    pending = [d for d in named if d.state not in done]
    if not pending and not now:
        return named
    if not pending:
        word = "open" if phrase.verb == "open" else "closed"
        raise SubgoalParseError(text, f"{object_phrase(named[0].ref())} is already {word}")
    if phrase.verb == "open":
        if phrase.unlock and any(d.state == "locked" for d in pending):
            pending = [d for d in pending if d.state == "locked"]
        carried = world.agent.carrying
        holds = carried.color if carried is not None and carried.type == "key" else None
        openable = [d for d in pending if d.state != "locked" or d.color == holds]
        if not openable and not now:
            return pending
        if not openable:
            door = pending[0]
            raise SubgoalParseError(
                text, f"the {door.color} door is locked; the agent must carry the {door.color} key to open it"
            )
        pending = openable
    return pending


def _resolve(text: str, phrase: _Phrase, world: WorldState, now: bool) -> ObjectRef:
    carried = world.agent.carrying
    pool = list(world.objects)
    if now:
        if phrase.verb == "drop":
            return _resolve_drop(text, phrase, world)
        if phrase.verb == "pick_up":
            _pick_up_ready(text, phrase, world)
    else:
        if phrase.obj_type is None:  # "drop it" in a later step: "it" is whatever is carried then
            raise SubgoalParseError(text, "say which object to drop")
        if phrase.verb == "drop" and carried is not None and _matches_carried(phrase, carried):
            return carried
        if carried is not None:  # a later step may drop or pick up again what the agent holds now
            pool.append(WorldObject(type=carried.type, color=carried.color, pos=world.agent.pos))
    named = _candidates(text, phrase, world, pool)
    if phrase.verb in ("open", "close") and named and phrase.obj_type == "door":
        named = _door_ready(text, phrase, named, world, now)
    wanted = _named(phrase.obj_type, phrase.color)
    if not named:
        if phrase.verb == "search" and world.observability == "partial":
            color = phrase.color if phrase.obj_type in COLORED_TYPES else None
            return ObjectRef(type=phrase.obj_type, color=color, loc=phrase.loc)
        known = sorted({_describe_obj(o) for o in world.objects if o.type == phrase.obj_type})
        hint = f"; known: {', '.join(known)}" if known else ""
        if phrase.verb != "search" and world.observability == "partial":
            hint += "; search for it first"
        qualifier = "" if phrase.states is None else " matching that description"
        raise SubgoalParseError(text, f"no {wanted}{qualifier} in the known world{hint}")
    if phrase.nearest:
        ax, ay = world.agent.pos
        best = min(abs(o.pos[0] - ax) + abs(o.pos[1] - ay) for o in named)
        named = [o for o in named if abs(o.pos[0] - ax) + abs(o.pos[1] - ay) == best]
    colors = sorted({o.color for o in named}, key=lambda c: (c is None, c or ""))
    if len(colors) > 1:
        listed = ", ".join(sorted({_describe_obj(o) for o in named}))
        raise SubgoalParseError(
            text, f"ambiguous: {phrase.obj_type}s of {len(colors)} colours fit ({listed}); name the colour"
        )
    return ObjectRef(type=phrase.obj_type, color=colors[0], loc=phrase.loc)


def _resolve_put(text: str, phrase: _Phrase, world: WorldState) -> tuple[ObjectRef, ObjectRef]:
    """(object, target) of a put_next: the object carried or known (the executor fetches it first),
    the target known."""
    assert phrase.target is not None
    carried = world.agent.carrying
    if carried is not None and _matches_carried(phrase, carried):
        obj = ObjectRef(type=carried.type, color=carried.color, loc=phrase.loc)
    else:
        obj = _resolve(text, replace(phrase, verb="go_to"), world, now=False)
    return obj, _resolve(text, phrase.target, world, now=False)


def _bare_ref(phrase: _Phrase) -> ObjectRef:
    assert phrase.obj_type is not None
    return ObjectRef(type=phrase.obj_type, color=phrase.color if phrase.obj_type in COLORED_TYPES else None, loc=phrase.loc)


def parse_subgoal(text: str, world: WorldState | None = None, *, now: bool = True) -> Subgoal:
    """The Subgoal (with canonical text) that `text` asks for, resolved against `world` if given.

    Accepts a language model's phrasing: labels and markdown ("**Final subgoal:** ..."), articles,
    extra words, synonyms (grab -> pick up, navigate -> go to, unlock -> open, find -> search for,
    put down -> drop), "gray". Without a world only the grammar is checked and a missing colour
    stays missing. With a world, a missing colour is filled in when the known candidates have one
    colour ("the locked door", "the nearest key", "the door I carry the key for" narrow them), and
    objects that are not known, or actions the world makes impossible, are rejected.

    `now=False` checks a later step of a plan against today's world: the object must exist (or,
    for search under partial observability, may be unseen) and be unambiguous, but what the agent
    carries and the door states need not allow the step yet ("open the green door" before the
    green key is picked up). Raises SubgoalParseError(text, reason).
    """
    if not text or not text.strip():
        raise SubgoalParseError(text, "the subgoal is empty")
    if len(text) > _MAX_PARSE_CHARS:
        raise SubgoalParseError(
            text[:80], f"too long for one subgoal ({len(text)} characters, at most {_MAX_PARSE_CHARS})"
        )
    phrase = _read_phrase(text, _words(text))
    _check_pair(text, phrase)
    if phrase.target is not None:
        _check_pair(text, phrase.target)
    target: ObjectRef | None = None
    if world is None:
        if phrase.obj_type is None:
            raise SubgoalParseError(text, "say which object to drop (without a world the carried object is unknown)")
        obj = _bare_ref(phrase)
        target = _bare_ref(phrase.target) if phrase.target is not None else None
    elif phrase.verb == "put_next":
        obj, target = _resolve_put(text, phrase, world)
    else:
        obj = _resolve(text, phrase, world, now)
    return Subgoal(verb=phrase.verb, object=obj, target=target, text=canonical_text(phrase.verb, obj, target))


# ---------------------------------------------------------------------------------------------
# The final subgoal of a chain-of-thought answer.
# ---------------------------------------------------------------------------------------------

_THINK_RE = re.compile(r"<think>.*?</think>", re.DOTALL | re.IGNORECASE)
_SUBGOAL_KEY_RE = re.compile(r'"subgoal"\s*:')
_SUBGOAL_LINE_RE = re.compile(
    r"^[\s*_#>\-•\d.)]*(?:final|next|chosen)?\s*(?:sub-?\s?goal)[*_\s]*[:\-–][*_\s]*(?P<rest>.*)$",
    re.IGNORECASE,
)
_LINE_MARKUP_RE = re.compile(r"^[\s*_#>\-•`]+|[\s*_`]+$")
# Only the last few "subgoal" keys, each with a few enclosing objects, are tried, so that an answer
# full of braces cannot make extraction quadratic.
_MAX_JSON_TRIES = 16
_MAX_JSON_DEPTH = 3


def _json_subgoal(text: str) -> str | None:
    """The "subgoal" string of the last JSON object in `text` that has one (fenced or bare)."""
    # strict=False reads a raw newline inside a string: small models write one in a long
    # "reasoning", even with llama.cpp's grammar on, and the object is otherwise well formed.
    decoder = json.JSONDecoder(strict=False)
    keys = [m.start() for m in _SUBGOAL_KEY_RE.finditer(text)][-_MAX_JSON_TRIES:]
    for key in reversed(keys):
        start = text.rfind("{", 0, key)
        for _ in range(_MAX_JSON_DEPTH):
            if start == -1:
                break
            try:
                obj, _ = decoder.raw_decode(text, start)
            except (json.JSONDecodeError, RecursionError):  # RecursionError: absurdly deep nesting
                obj = None
            if isinstance(obj, dict) and "subgoal" in obj:
                value = obj["subgoal"]
                if isinstance(value, dict):
                    value = value.get("text")
                if isinstance(value, str) and value.strip():
                    return value.strip()
                break
            start = text.rfind("{", 0, start)  # the key sits in a nested object: try the enclosing one
    return None


def extract_final_subgoal(completion: str) -> str:
    """The final subgoal text of a chain-of-thought completion, not yet parsed.

    In order: the "subgoal" of the last JSON object that has one (also inside ```json fences; a
    nested {"subgoal": {"text": ...}} works too), the last "Subgoal: ..." / "Final subgoal: ..."
    line (or the line after it when the label stands alone), else the last non-empty line.
    <think>...</think> blocks are ignored. An empty completion gives "".
    """
    text = _THINK_RE.sub("", completion) if "<think>" in completion.lower() else completion
    if not text.strip():
        text = completion
    if '"subgoal"' in text:
        found = _json_subgoal(text)
        if found is not None:
            return found
    lines = [ln for ln in (_LINE_MARKUP_RE.sub("", raw) for raw in text.splitlines()) if ln.strip()]
    for i in range(len(lines) - 1, -1, -1):
        m = _SUBGOAL_LINE_RE.match(lines[i])
        if m is None:
            continue
        rest = _LINE_MARKUP_RE.sub("", m.group("rest")).strip()
        if rest:
            return rest
        if i + 1 < len(lines):
            return lines[i + 1].strip()
    return lines[-1].strip() if lines else ""
