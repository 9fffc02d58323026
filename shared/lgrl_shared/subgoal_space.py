"""The subgoals that are valid in one world: what a structured-output schema may offer a model.

Built from the grammar, not beside it: every verb of `grammar.VERB_PHRASES` is paired with every
object the world or the mission names, and a candidate is kept only if `parse_subgoal` accepts
its canonical text against the world (so a verb, a mission form or a world rule added to the
grammar changes this list with no change here). The result is exactly the set of answers the
planner service would accept for this world, in a stable order, so an enum built from it makes
an invalid answer impossible for a server that enforces the schema.

Objects considered:
- every object of the known world, and what the agent carries;
- every "[colour] TYPE" the mission text names (its target, and whatever a longer mission form
  mentions), since under partial observability the target is searched for before it is seen;
- under partial observability, the key of each locked door's colour: the key may be unseen.
"""

from __future__ import annotations

import re
from collections.abc import Iterable

from lgrl_shared.grammar import COLORED_TYPES, VERB_OBJECT_TYPES, VERB_PHRASES, SubgoalParseError, canonical_text, parse_subgoal
from lgrl_shared.schemas import COLORS, OBJECT_TYPES, ObjectRef, Subgoal, WorldState

_MISSION_OBJECT_RE = re.compile(
    rf"\b(?:(?P<color>{'|'.join(COLORS)}) )?(?P<type>{'|'.join(t for t in OBJECT_TYPES if t != 'wall')})s?\b"
)


def mission_objects(mission: str) -> list[ObjectRef]:
    """Every "[colour] TYPE" the mission text names, in order of mention, without repeats."""
    refs: list[ObjectRef] = []
    for m in _MISSION_OBJECT_RE.finditer(" ".join(mission.lower().split())):
        obj_type = m.group("type")
        color = m.group("color") if obj_type in COLORED_TYPES else None
        ref = ObjectRef(type=obj_type, color=color)
        if ref not in refs:
            refs.append(ref)
    return refs


def _candidate_objects(world: WorldState) -> list[ObjectRef]:
    refs: list[ObjectRef] = [o.ref() for o in world.objects]
    if world.agent.carrying is not None:
        refs.append(world.agent.carrying)
    refs.extend(mission_objects(world.mission))
    if world.observability == "partial":
        refs.extend(ObjectRef(type="key", color=o.color) for o in world.objects if o.type == "door" and o.state == "locked")
    return list(dict.fromkeys(refs))  # ObjectRef is frozen, hence hashable: first mention wins


def _texts(verb: str, ref: ObjectRef, refs: list[ObjectRef]) -> list[str]:
    """The canonical texts of `verb` on `ref`: one, or for a verb that takes a second object
    (a grammar with "put X next to Y") one per other candidate as that object."""
    try:
        return [canonical_text(verb, ref)]
    except SubgoalParseError:
        pass
    texts = []
    for target in refs:
        if target == ref:
            continue
        try:
            texts.append(canonical_text(verb, ref, target))  # type: ignore[call-arg]  # grammars with a target
        except (SubgoalParseError, TypeError):
            continue
    return texts


def _accepted(text: str, world: WorldState) -> Subgoal | None:
    try:
        parsed = parse_subgoal(text, world)
    except SubgoalParseError:
        return None
    # A candidate the parser reads as another subgoal (a colour filled in, "it" resolved) is
    # that other subgoal's business: only texts that are their own canonical form are offered.
    return parsed if parsed.text == text else None


def valid_subgoals(world: WorldState, verbs: Iterable[str] | None = None) -> list[Subgoal]:
    """The subgoals `parse_subgoal` accepts in `world`, in verb order then object order."""
    objects = _candidate_objects(world)
    out: list[Subgoal] = []
    seen: set[str] = set()
    for verb in verbs if verbs is not None else VERB_PHRASES:
        for ref in objects:
            if ref.type not in VERB_OBJECT_TYPES.get(verb, ()):
                continue
            for text in _texts(verb, ref, objects):
                sg = _accepted(text, world)
                if sg is not None and sg.text not in seen:
                    seen.add(sg.text)
                    out.append(sg)
    return out
