"""How the mission and the subgoal sit in the policy's token row.

Two layouts, both read by the one text GRU of the model:
- `split` (the default): the mission in the first half of the row, the subgoal in the second.
  The GRU reads each half on its own and the model concatenates the two final states. Distinct
  missions and distinct subgoals are far fewer than distinct (mission, subgoal) pairs, and each
  half is half as long, so the PPO update's text branch costs about half as much as `joint`'s.
- `joint`: "mission subgoal" as one sentence, one GRU state. Runs made before `split` existed
  use it; their run.json has no `text_layout`, and loading one means `joint`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TEXT_LAYOUTS = ("split", "joint")
LEGACY_TEXT_LAYOUT = "joint"
"""What a run.json without `text_layout` was trained with."""


def encode_text(text: str, max_len: int) -> np.ndarray:
    """`text`'s token ids in a PAD_ID-padded row of `max_len` (cut at `max_len`)."""
    from lgrl_shared.vocab import VOCAB

    row = np.zeros(max_len, dtype=np.int64)
    ids = VOCAB.encode(text, max_len)[:max_len]
    row[: len(ids)] = ids
    return row


@dataclass(frozen=True)
class TextLayout:
    kind: str = "split"
    tokens: int = 24
    """length of the whole row; in `split`, each half holds one text."""

    def __post_init__(self) -> None:
        if self.kind not in TEXT_LAYOUTS:
            raise ValueError(f"text layout {self.kind!r} is not one of {', '.join(TEXT_LAYOUTS)}")
        if self.kind == "split" and (self.tokens < 2 or self.tokens % 2):
            raise ValueError(f"the split text layout needs an even max_text_tokens >= 2, got {self.tokens}")

    @property
    def split(self) -> bool:
        return self.kind == "split"

    @property
    def slot(self) -> int:
        """Tokens per text: half the row in `split`, the whole row in `joint`."""
        return self.tokens // 2 if self.split else self.tokens

    def encode(self, mission: str, subgoal: str) -> np.ndarray:
        """The token row for `mission` and the current `subgoal` ("" when the policy sees none)."""
        if not self.split:
            return encode_text(f"{mission} {subgoal}" if subgoal else mission, self.tokens)
        return np.concatenate([encode_text(mission, self.slot), encode_text(subgoal, self.slot)])
