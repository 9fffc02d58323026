"""`noisy-rule`: a SIMULATED imperfect LLM, for studying how training copes with wrong guidance.

It is not a language model. It takes the rule planner's plan and, at a seeded, configurable rate,
writes an answer with one of the errors LLM planners make:
- wrong_colour: the right action on an object of another colour;
- wrong_object: the action on another object of the world;
- skipped_step: the step after the next one;
- unparseable: an answer the grammar cannot read (chatter, an impossible action, nothing).
The answer is TEXT and goes through the same parser, re-ask and fallback path as an LLM's answer
(dialogue.converse), so an error the world rejects (a colour that is not there) is re-asked and
may then fall back to the rule backend, while a plausible wrong subgoal gets through, as it would
from a real model. Its model name and every answer say "simulated".

Each answer is a pure function of (seed, error rate, request, ask number): the same request gives
the same answer in any process, so runs are reproducible and answers cacheable.
"""

from __future__ import annotations

import hashlib
import json
import random
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from lgrl_shared.grammar import COLORED_TYPES, VERB_OBJECT_TYPES, canonical_text
from lgrl_shared.schemas import COLORS, ObjectRef, Subgoal, WorldState

from lgrl_planner.backends.base import BackendAnswer
from lgrl_planner.backends.dialogue import CallLog, Completion, converse
from lgrl_planner.backends.rule import DEFAULT_RULES, RuleOptions, backend_identity
from lgrl_planner.backends.rule_backend import plan_or_fail
from lgrl_planner.cache import planned_world_json
from lgrl_planner.prompts import PROMPT_VERSION, Message

NOISY_BACKEND = "noisy-rule"
DRAWS_VERSION = 2
"""in the cache identity: version 1 drew from the world with its step counters, which the cache key
leaves out, so a cached answer could differ from a fresh one."""
ERROR_KINDS: tuple[str, ...] = ("wrong_colour", "wrong_object", "skipped_step", "unparseable")

# What a confused model writes instead of a subgoal: chatter, an impossible action, nothing.
_UNPARSEABLE: tuple[str, ...] = (
    "The agent should think carefully about the environment before acting.",
    "Subgoal: fly to the moon",
    "Subgoal: pick up the door",
    "",
)


@dataclass(frozen=True)
class NoisyConfig:
    error_rate: float = 0.2
    seed: int = 0
    kinds: tuple[str, ...] = ERROR_KINDS
    rules: RuleOptions = DEFAULT_RULES  # the options of the rule plan the errors are put into

    def __post_init__(self) -> None:
        if not 0.0 <= self.error_rate <= 1.0:
            raise ValueError(f"noisy-rule error_rate must be in [0, 1], got {self.error_rate}")
        unknown = [k for k in self.kinds if k not in ERROR_KINDS]
        if unknown or not self.kinds:
            raise ValueError(f"noisy-rule error kinds {list(self.kinds)} invalid; choose from {', '.join(ERROR_KINDS)}")


def _wrong_colour(sg: Subgoal, world: WorldState, rng: random.Random) -> str | None:
    if sg.object.type not in COLORED_TYPES or sg.object.color is None:
        return None
    color = rng.choice([c for c in COLORS if c != sg.object.color])
    return canonical_text(sg.verb, ObjectRef(type=sg.object.type, color=color), sg.target)


def _wrong_object(sg: Subgoal, world: WorldState, rng: random.Random) -> str | None:
    others = sorted(
        {o.ref() for o in world.objects if o.type in VERB_OBJECT_TYPES["go_to"] and o.ref() != sg.object},
        key=lambda r: (r.type, r.color or ""),
    )
    if not others:
        return None
    obj = rng.choice(others)
    # Keep the verb where it fits the other object ("pick up" a ball for a key), else walk to it.
    verb = sg.verb if obj.type in VERB_OBJECT_TYPES[sg.verb] else "go_to"
    return canonical_text(verb, obj, sg.target if verb == "put_next" else None)


def _skipped_step(plan: list[Subgoal]) -> str | None:
    return plan[1].text if len(plan) > 1 else None


def _answer_text(subgoal_text: str, rest: list[Subgoal], note: str) -> str:
    return json.dumps(
        {"reasoning": f"[simulated noisy-rule] {note}", "subgoal": subgoal_text, "plan": [subgoal_text, *(s.text for s in rest)]}
    )


class NoisyRuleBackend:
    """The rule plan with seeded LLM-like errors (a simulation, labelled as such)."""

    name = NOISY_BACKEND
    local = True  # the rule planner plus seeded draws: no network, see BackendChain.is_local

    def __init__(self, config: NoisyConfig) -> None:
        self.config = config
        self.model = f"simulated-noisy-rule(error_rate={config.error_rate:g},seed={config.seed})"

    def cache_identity(self) -> dict[str, Any]:
        return {
            "backend": self.name,
            "model": self.model,
            "kinds": list(self.config.kinds),
            "rule": backend_identity(self.config.rules),
            "prompt_version": PROMPT_VERSION,
            "draws": DRAWS_VERSION,
        }

    async def plan(self, world: WorldState, history: Sequence[Subgoal], description: str) -> BackendAnswer:
        plan = plan_or_fail(world, history, self.name, self.config.rules)

        async def complete(messages: list[Message], log: CallLog) -> Completion:
            ask = len(log.completions) + 1
            return Completion(text=self.answer(world, history, plan, ask))

        return await converse(complete, world, history, description, backend=self.name, model=self.model)

    async def aclose(self) -> None:
        return None

    # --- the simulation ----------------------------------------------------------------------

    def _rng(self, world: WorldState, history: Sequence[Subgoal], ask: int) -> random.Random:
        # sha256 rather than hash(): Python salts str hashes per process, and answers must agree
        # across processes and runs.
        # The world less its step counters, as in the cache key: an answer must be a function of
        # its key, or which request filled the cache first would change later runs' answers.
        payload = json.dumps(
            {
                "seed": self.config.seed,
                "world": json.loads(planned_world_json(world)),
                "history": [[s.verb, s.object.type, s.object.color] for s in history],
                "ask": ask,
            },
            sort_keys=True,
        )
        return random.Random(int.from_bytes(hashlib.sha256(payload.encode()).digest()[:8], "big"))

    def answer(self, world: WorldState, history: Sequence[Subgoal], plan: list[Subgoal], ask: int) -> str:
        """The simulated answer text for ask number `ask` (1, or 2 for the re-ask)."""
        rng = self._rng(world, history, ask)
        sg = plan[0]
        if rng.random() >= self.config.error_rate:
            return _answer_text(sg.text, plan[1:], "no error injected")
        kind = rng.choice(self.config.kinds)
        if kind == "unparseable":
            return rng.choice(_UNPARSEABLE)
        if kind == "skipped_step":
            text = _skipped_step(plan)
            rest = plan[2:]
        else:
            text = (_wrong_colour if kind == "wrong_colour" else _wrong_object)(sg, world, rng)
            rest = plan[1:]
        if text is None:  # the error does not apply here (one-step plan, colourless object)
            return _answer_text(sg.text, plan[1:], f"{kind} did not apply; no error injected")
        return _answer_text(text, rest, f"injected {kind}; the rule plan says {sg.text!r}")
