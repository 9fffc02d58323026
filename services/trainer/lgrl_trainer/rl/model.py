"""The paper's actor-critic: text GRU + image ConvNet + LSTM memory -> actor and critic heads.

Contract (torch-ac's): `forward(obs, memory) -> (logits, value, memory)` for one step of a batch
of envs, and `memory_size`. `forward_sequence` runs a minibatch of recurrence chunks during the
PPO update. The text input is laid out as `lgrl_trainer.rl.text_layout` says: `split` (mission and
subgoal read apart, states concatenated) or `joint` (one sentence). Three things keep it fast
on a CPU:
- the text GRU runs once per distinct text of a batch (most envs share a mission/subgoal; in
  `split`, once per distinct mission and once per distinct subgoal);
- the ConvNet runs over every frame of a minibatch at once;
- the LSTM runs in one nn.LSTM call over the chunks, cut into segments at episode starts so
  that no memory leaks from one episode into the next.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from lgrl_trainer.rl.config import ModelConfig
from lgrl_trainer.rl.text_layout import TextLayout


TEXT_FUSIONS: tuple[str, ...] = ("concat", "film")
"""`concat`: the paper's model, text features meet the image features only at the heads.
`film`: the text also scales and shifts the channels of the first two conv layers (FiLM, Perez
et al. 2018), so "which object" is computed where the objects are seen, not left to the heads'
one hidden layer."""


def _film(h: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
    """ReLU((1 + gamma) * h + beta), gamma and beta per channel from `params` (B, 2C)."""
    gamma, beta = params.unsqueeze(-1).unsqueeze(-1).chunk(2, dim=1)
    return torch.relu((1 + gamma) * h + beta)


class Obs(NamedTuple):
    """A batch of observations: the egocentric image and the token ids the policy reads."""

    image: torch.Tensor  # (B, 7, 7, 3) uint8
    text: torch.Tensor  # (B, L) int64, PAD_ID-padded
    text_id: torch.Tensor | None = None
    """(B,) int64, optional: equal ids <=> equal text rows; finding distinct texts by id is much
    cheaper than torch.unique over rows."""


def _init_linear(module: nn.Module) -> None:
    # Row-normalised Gaussian init (rl-starter-files): small, well-scaled initial logits.
    if isinstance(module, nn.Linear):
        module.weight.data.normal_(0, 1)
        module.weight.data *= 1 / torch.sqrt(module.weight.data.pow(2).sum(1, keepdim=True))
        if module.bias is not None:
            module.bias.data.fill_(0)


class ACModel(nn.Module):
    def __init__(self, cfg: ModelConfig, use_text: bool = True) -> None:
        super().__init__()
        if cfg.vocab_size <= 0:
            raise ValueError("ModelConfig.vocab_size must be set (len(VOCAB)) before building the model")
        self.cfg = cfg
        self.use_text = use_text
        self.layout = TextLayout(cfg.text_layout, cfg.max_text_tokens)
        self.text_dim = cfg.text_hidden * (2 if self.layout.split else 1)
        """width of the text features: one GRU state per text of the layout."""
        self.image_conv = nn.Sequential(
            nn.Conv2d(3, 16, (2, 2)),
            nn.ReLU(),
            nn.MaxPool2d((2, 2)),
            nn.Conv2d(16, 32, (2, 2)),
            nn.ReLU(),
            nn.Conv2d(32, cfg.image_embedding, (2, 2)),
            nn.ReLU(),
        )
        self.memory_rnn = nn.LSTM(cfg.image_embedding, cfg.memory_hidden, batch_first=True)
        self.word_embedding = nn.Embedding(cfg.vocab_size, cfg.word_embedding, padding_idx=0)
        self.text_rnn = nn.GRU(cfg.word_embedding, cfg.text_hidden, batch_first=True)
        if cfg.text_fusion not in TEXT_FUSIONS:
            raise ValueError(f"unknown text fusion {cfg.text_fusion!r}; use one of {', '.join(TEXT_FUSIONS)}")
        self.film = cfg.text_fusion == "film"
        if self.film:
            # Per-channel scale and shift of the first two conv layers' outputs, from the text.
            self.film_layers = nn.ModuleList([nn.Linear(self.text_dim, 2 * 16), nn.Linear(self.text_dim, 2 * 32)])
        embedding = cfg.memory_hidden + self.text_dim
        self.actor = nn.Sequential(nn.Linear(embedding, cfg.head_hidden), nn.Tanh(), nn.Linear(cfg.head_hidden, cfg.num_actions))
        self.critic = nn.Sequential(nn.Linear(embedding, cfg.head_hidden), nn.Tanh(), nn.Linear(cfg.head_hidden, 1))
        self.apply(_init_linear)

    @property
    def memory_size(self) -> int:
        return 2 * self.cfg.memory_hidden

    # -- parts ---------------------------------------------------------------------------

    def _image_features(self, image: torch.Tensor, text_feat: torch.Tensor | None = None) -> torch.Tensor:
        x = image.permute(0, 3, 1, 2).float()
        conv = self.image_conv
        if self.film:
            h = conv[2](_film(conv[0](x), self.film_layers[0](text_feat)))
            h = _film(conv[3](h), self.film_layers[1](text_feat))  # (B, 32, 2, 2) on a 7x7 view
        else:
            h = conv[:5](x)  # (B, 32, 2, 2) on a 7x7 view
        last = conv[5]
        if h.shape[2:] != last.kernel_size:
            return conv[5:](h).flatten(1)
        # The last conv's kernel covers its whole input: it is a linear layer on the flattened
        # input (the same weights, the same (c, y, x) order), which runs a good deal faster on a
        # CPU than a 1x1-output convolution, forward and backward.
        return torch.relu(F.linear(h.flatten(1), last.weight.flatten(1), last.bias))

    def text_features(self, text: torch.Tensor, text_id: torch.Tensor | None = None) -> torch.Tensor:
        """Text features of each row of `text` (B, L) -> (B, text_dim).

        `joint`: the GRU state after the row's last real token. `split`: the states after the
        mission half and after the subgoal half, concatenated (zeros for an empty subgoal).
        The GRU runs once per distinct text, over the longest real length only.
        """
        if text_id is not None:
            ids, inverse = torch.unique(text_id, return_inverse=True)
            first = torch.empty(ids.shape[0], dtype=torch.int64).scatter_(0, inverse, torch.arange(text.shape[0]))
            uniq = text[first]
        else:
            uniq, inverse = torch.unique(text, dim=0, return_inverse=True)
        if not self.layout.split:
            return self._gru_last(uniq)[inverse]
        if uniq.shape[1] != self.layout.tokens:
            raise ValueError(f"split text rows hold {self.layout.tokens} token ids (mission half, subgoal half), got {uniq.shape[1]}")
        rows = uniq.shape[0]
        halves = torch.cat([uniq[:, : self.layout.slot], uniq[:, self.layout.slot :]])  # missions, then subgoals
        texts, which = torch.unique(halves, dim=0, return_inverse=True)
        feats = self._gru_last(texts)[which]
        return torch.cat([feats[:rows], feats[rows:]], dim=1)[inverse]

    def _gru_last(self, rows: torch.Tensor) -> torch.Tensor:
        # Rows are right-padded with PAD_ID (0): the state after the last real token is the
        # row's feature; an empty row's feature is zero.
        lengths = (rows != 0).sum(1)
        steps = max(int(lengths.max()), 1)
        out, _ = self.text_rnn(self.word_embedding(rows[:, :steps]))
        last = out[torch.arange(rows.shape[0]), (lengths - 1).clamp(min=0)]
        return last * (lengths > 0).unsqueeze(1).to(last.dtype)

    def _text_or_zeros(self, obs: Obs, rows: int) -> torch.Tensor:
        if self.use_text:
            return self.text_features(obs.text, obs.text_id)
        return torch.zeros(rows, self.text_dim)

    def heads(self, memory_out: torch.Tensor, text_feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Actor logits (B, A) and critic values (B,) from the two branches' features."""
        emb = torch.cat([memory_out, text_feat], dim=1)
        return self.actor(emb), self.critic(emb).squeeze(1)

    # -- one step (rollouts, evaluation) --------------------------------------------------

    def forward(
        self, obs: Obs, memory: torch.Tensor, text_features: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One step for a batch: (logits (B, A), value (B,), new memory (B, memory_size)).

        The caller zeroes the memory of envs whose episode just started. `text_features`, when
        given, stands for `text_features(obs.text)` (rollouts cache it per distinct text).
        """
        h, c = memory.chunk(2, dim=1)
        if text_features is None:
            text_features = self._text_or_zeros(obs, obs.image.shape[0])
        x = self._image_features(obs.image, text_features).unsqueeze(1)
        out, (h, c) = self.memory_rnn(x, (h.unsqueeze(0).contiguous(), c.unsqueeze(0).contiguous()))
        logits, value = self.heads(out[:, 0], text_features)
        return logits, value, torch.cat([h[0], c[0]], dim=1)

    # -- recurrence chunks (PPO update) ---------------------------------------------------

    def forward_sequence(
        self, obs: Obs, memory: torch.Tensor, masks: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Logits (N*T, A) and values (N*T,) for N chunks of T consecutive steps.

        obs tensors are (N*T, ...) in chunk-major order (chunk n's steps are rows n*T .. n*T+T-1);
        memory (N, memory_size) is the memory before each chunk's first step; masks (N, T) are 0
        where an episode starts at that step (memory reset before it) and 1 elsewhere.
        """
        text_feat = self._text_or_zeros(obs, obs.image.shape[0])
        memory_out = self.memory_features(obs, memory, masks, text_feat)
        return self.heads(memory_out, text_feat)

    def memory_features(
        self, obs: Obs, memory: torch.Tensor, masks: torch.Tensor, text_feat: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The image branch of `forward_sequence`: ConvNet then LSTM -> (N*T, memory_hidden).
        With FiLM fusion the ConvNet reads `text_feat` too."""
        n, t = masks.shape
        feats = self._image_features(obs.image, text_feat)  # (N*T, F)
        return self._lstm_segments(feats, memory, masks, n, t)

    def _lstm_segments(self, feats: torch.Tensor, memory: torch.Tensor, masks: torch.Tensor, n: int, t: int) -> torch.Tensor:
        # A segment is a run of steps inside one chunk and one episode. Segments are laid out as
        # rows of a padded (S, T) batch; padding comes after the real steps, so the causal LSTM's
        # outputs at real steps do not depend on it, and no packing is needed.
        starts = masks == 0
        starts[:, 0] = True
        flat_starts = starts.reshape(-1)
        seg = torch.cumsum(flat_starts.long(), 0) - 1  # segment id of every step
        start_idx = torch.nonzero(flat_starts, as_tuple=False).squeeze(1)
        pos = torch.arange(n * t) - start_idx[seg]
        num_seg = start_idx.shape[0]
        padded = feats.new_zeros(num_seg, t, feats.shape[1])
        padded[seg, pos] = feats
        # Initial state: the chunk's stored memory for a segment at the chunk's first step
        # (times its mask), zeros for a segment that starts with a new episode.
        chunk_of_seg = start_idx // t
        first_in_chunk = (start_idx % t) == 0
        keep = (first_in_chunk & (masks.reshape(-1)[start_idx] != 0)).to(feats.dtype).unsqueeze(1)
        h0, c0 = (memory[chunk_of_seg] * keep).chunk(2, dim=1)
        out, _ = self.memory_rnn(padded, (h0.unsqueeze(0).contiguous(), c0.unsqueeze(0).contiguous()))
        return out[seg, pos]

    def forward_sequence_stepwise(
        self, obs: Obs, memory: torch.Tensor, masks: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Reference for `forward_sequence`: the same chunks stepped one at a time (tests)."""
        n, t = masks.shape
        image = obs.image.reshape(n, t, *obs.image.shape[1:])
        text = obs.text.reshape(n, t, -1)
        logits, values = [], []
        for i in range(t):
            memory = memory * masks[:, i : i + 1]
            lg, v, memory = self.forward(Obs(image[:, i], text[:, i]), memory)
            logits.append(lg)
            values.append(v)
        return torch.stack(logits, 1).reshape(n * t, -1), torch.stack(values, 1).reshape(n * t)
