"""A trained policy as an evaluation Agent (lgrl_trainer.runs.episodes.Agent): one env, one step at a time.

It reads what it was trained to read: the mission, plus the current subgoal for the methods
that show it (`reasoning-only`, `lgrl`), tokenised with the shared vocabulary, and keeps its
LSTM memory across the episode.
"""

from __future__ import annotations

import logging
import math

from collections.abc import Sequence
from pathlib import Path

import torch

from lgrl_shared.schemas import Subgoal
from lgrl_shared.vocab import VOCAB
from lgrl_trainer.rl.config import TrainConfig, policy_sees_subgoal
from lgrl_trainer.rl.model import Obs
from lgrl_trainer.runs.checkpoint import check_vocab, load_checkpoint, read_run_file


def load_run_config(run_dir: Path) -> TrainConfig:
    from lgrl_trainer.runs.train_args import config_from_dict

    return config_from_dict(read_run_file(run_dir)["settings"])


log = logging.getLogger(__name__)


class PolicyAgent:
    """The checkpointed policy of a run directory; `greedy` picks the most likely action, else an
    action is sampled from softmax(logits / temperature) (1.0: as in training)."""

    def __init__(self, run_dir: str | Path, greedy: bool = True, seed: int = 0, temperature: float = 1.0) -> None:
        from lgrl_trainer.runs.train import build_model

        # Batch-1 steps: extra threads only add synchronisation (36 ms vs 0.3 ms per LSTM step
        # measured on the two shared cores here).
        torch.set_num_threads(1)
        run_dir = Path(run_dir)
        self.cfg = load_run_config(run_dir)
        self.model = build_model(self.cfg)
        ckpt = load_checkpoint(run_dir)
        check_vocab(ckpt, run_dir)
        self.model.load_state_dict(ckpt["model"])
        self.model.eval()
        self.greedy = greedy
        self.temperature = check_temperature(temperature)
        self.method = self.cfg.method
        self.needs_planner = policy_sees_subgoal(self.method)
        self._show_subgoal = policy_sees_subgoal(self.method)
        self._gen = torch.Generator().manual_seed(seed)
        self._memory = torch.zeros(1, self.model.memory_size)
        self._text_key: tuple[str, str] | None = None
        self._text: torch.Tensor | None = None
        self._text_feat: torch.Tensor | None = None
        self.unknown_words: set[str] = set()
        """Words met that the vocabulary does not have (each warned about once)."""
        self.last_probs: torch.Tensor | None = None
        """The action distribution of the last act, (7,): what a diagnostic reads of the policy."""

    def reset(self, env, obs) -> None:
        self._memory = torch.zeros(1, self.model.memory_size)

    def _warn_unknown(self, text: str) -> None:
        for word in VOCAB.unknown_words(text):
            if word not in self.unknown_words:
                self.unknown_words.add(word)
                log.warning("the policy meets the word %r, which vocabulary %s does not have: it reads it as <unk> "
                            "(in %r)", word, VOCAB.version, text)

    def text_key(self, obs, subgoal: Subgoal | None) -> tuple[str, str]:
        """What the policy reads: the mission, and the subgoal for the methods that show it."""
        return obs["mission"], subgoal.text if (subgoal is not None and self._show_subgoal) else ""

    def encode_text(self, key: tuple[str, str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Tokens (1, L) and text GRU features (1, F) of a text key; a word the vocabulary does
        not have is read as <unk>, and said once per word."""
        self._warn_unknown(" ".join(key))
        tokens = torch.from_numpy(self.model.layout.encode(*key)).unsqueeze(0)
        return tokens, self.model.text_features(tokens)

    @torch.no_grad()
    def act(self, env, obs, subgoal: Subgoal | None, plan: Sequence[Subgoal]) -> int:
        text = self.text_key(obs, subgoal)
        if text != self._text_key:  # tokenise and run the text GRU only when the text changes
            self._text_key = text
            self._text, self._text_feat = self.encode_text(text)
        image = torch.from_numpy(obs["image"]).unsqueeze(0)
        logits, _, self._memory = self.model(Obs(image, self._text), self._memory, self._text_feat)
        probs = torch.softmax(logits, dim=1)
        self.last_probs = probs[0]
        if self.greedy:
            return int(logits.argmax(1))
        sampled = probs if self.temperature == 1.0 else torch.softmax(logits / self.temperature, dim=1)
        return int(torch.multinomial(sampled, 1, generator=self._gen))


def check_temperature(temperature: float) -> float:
    """A sampling temperature, which must be positive (use greedy for the limit at 0)."""
    if not (temperature > 0.0 and math.isfinite(temperature)):
        raise ValueError(f"a sampling temperature must be a positive number, not {temperature!r} (greedy is its limit at 0)")
    return float(temperature)


def episode_generator(seed: int, episode_seed: int) -> torch.Generator:
    """The sampling generator of one evaluation episode: a function of the two seeds only, so an
    episode samples the same actions whichever episodes share its batch."""
    return torch.Generator().manual_seed((seed * 1_000_003 + episode_seed) % (1 << 63))


FORWARD_ROWS = 32
"""BatchedPolicy runs the model on blocks of this many slots, whichever of them act. A forward over
3 rows rounds differently from one over 32 (by about 1e-6 in the logits), so with a forward over
just the slots that act, a sampled action could flip with the planner's timing. In a block of
fixed shape a row's result depends on its own inputs only: the figures of `eval --batch N` are
then the same for every N and however fast the planner answers."""


class BatchedPolicy:
    """The checkpointed policy acting for `slots` episodes at once: one forward per step and block
    of FORWARD_ROWS slots with a slot that needs an action, each slot with its own memory, text
    and generator."""

    def __init__(self, run_dir: str | Path, slots: int, greedy: bool = False, seed: int = 0,
                 temperature: float = 1.0) -> None:
        self._one = PolicyAgent(run_dir, greedy=greedy, seed=seed, temperature=temperature)  # loads and checks the run
        self.model, self.greedy, self.seed = self._one.model, greedy, seed
        self.temperature = self._one.temperature
        self.needs_planner, self.method = self._one.needs_planner, self._one.method
        rows = -(-slots // FORWARD_ROWS) * FORWARD_ROWS
        self._memory = torch.zeros(rows, self.model.memory_size)
        self._image = torch.zeros(rows, 7, 7, 3, dtype=torch.uint8)
        tokens, feat = self._one.encode_text(("", ""))  # the shapes; rows of idle slots are never read
        self._tokens = tokens.repeat(rows, 1)
        self._feat = feat.repeat(rows, 1)
        self._text_key: list[tuple[str, str] | None] = [None] * rows
        self._gen: list[torch.Generator | None] = [None] * rows

    def reset_slot(self, slot: int, episode_seed: int) -> None:
        self._memory[slot] = 0.0
        self._gen[slot] = episode_generator(self.seed, episode_seed)

    @torch.no_grad()
    def act(self, requests: Sequence[tuple[int, dict, Subgoal | None]]) -> list[int]:
        """Actions for (slot, obs, subgoal) requests, in their order."""
        for slot, obs, subgoal in requests:
            text = self._one.text_key(obs, subgoal)
            if text != self._text_key[slot]:  # the text GRU runs only when a slot's text changes
                self._text_key[slot] = text
                tokens, feat = self._one.encode_text(text)
                self._tokens[slot], self._feat[slot] = tokens[0], feat[0]
            self._image[slot] = torch.from_numpy(obs["image"])
        slots = [slot for slot, _, _ in requests]
        probs: dict[int, torch.Tensor] = {}
        for start in sorted({s - s % FORWARD_ROWS for s in slots}):
            block = slice(start, start + FORWARD_ROWS)
            logits, _, memory = self.model(Obs(self._image[block], self._tokens[block]), self._memory[block], self._feat[block])
            p = logits if self.greedy else torch.softmax(logits / self.temperature, dim=1)
            for s in slots:
                if start <= s < start + FORWARD_ROWS:
                    self._memory[s] = memory[s - start]
                    probs[s] = p[s - start]
        if self.greedy:
            return [int(probs[s].argmax()) for s in slots]
        return [int(torch.multinomial(probs[s], 1, generator=self._gen[s])) for s in slots]

    def slot_agent(self, slot: int) -> _SlotAgent:
        return _SlotAgent(self, slot)


class _SlotAgent:
    """What an episode loop needs of its agent (reset, stuck) for one slot of a BatchedPolicy."""

    stuck = False

    def __init__(self, policy: BatchedPolicy, slot: int) -> None:
        self.policy, self.slot = policy, slot
        self.episode_seed = 0

    def reset(self, env, obs) -> None:
        self.policy.reset_slot(self.slot, self.episode_seed)
