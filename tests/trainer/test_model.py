"""The actor-critic: the fused sequence path equals stepping, memory resets at episode starts,
the text GRU's de-duplication changes nothing."""

from __future__ import annotations

import pytest
import torch

torch.set_num_threads(1)  # two shared cores: more threads only contend

from lgrl_shared.vocab import VOCAB
from lgrl_trainer.config import ModelConfig
from lgrl_trainer.model import ACModel, Obs


def _model(seed: int = 0) -> ACModel:
    torch.manual_seed(seed)
    return ACModel(ModelConfig(vocab_size=len(VOCAB), max_text_tokens=8))


def _obs(batch: int, seed: int, texts: int = 3) -> Obs:
    g = torch.Generator().manual_seed(seed)
    image = torch.randint(0, 11, (batch, 7, 7, 3), generator=g, dtype=torch.uint8)
    table = torch.randint(2, len(VOCAB), (texts, 8), generator=g)
    table[0, 5:] = 0  # one padded row
    ids = torch.randint(0, texts, (batch,), generator=g)
    return Obs(image, table[ids], ids)


def test_forward_shapes_and_memory_size() -> None:
    m = _model()
    logits, value, memory = m(_obs(5, 0), torch.zeros(5, m.memory_size))
    assert m.memory_size == 128
    assert logits.shape == (5, 7) and value.shape == (5,) and memory.shape == (5, 128)


@pytest.mark.parametrize("reset_at", [[], [(0, 2)], [(1, 1), (1, 3), (2, 0)]])
def test_sequence_path_equals_stepping(reset_at: list[tuple[int, int]]) -> None:
    m = _model()
    n, t = 3, 4
    obs = _obs(n * t, 1)
    memory = torch.randn(n, m.memory_size, generator=torch.Generator().manual_seed(2))
    masks = torch.ones(n, t)
    for c, s in reset_at:
        masks[c, s] = 0.0
    lg1, v1 = m.forward_sequence(obs, memory, masks)
    lg2, v2 = m.forward_sequence_stepwise(obs, memory, masks)
    assert torch.allclose(lg1, lg2, atol=1e-5) and torch.allclose(v1, v2, atol=1e-5)


def test_memory_does_not_leak_across_an_episode_start() -> None:
    m = _model()
    obs = _obs(4, 3)
    masks = torch.tensor([[1.0, 1.0, 0.0, 1.0]])
    a = m.forward_sequence(obs, torch.zeros(1, m.memory_size), masks)[0]
    b = m.forward_sequence(obs, torch.full((1, m.memory_size), 5.0), masks)[0]
    assert not torch.allclose(a[:2], b[:2])  # the stored memory matters before the reset ...
    assert torch.allclose(a[2:], b[2:], atol=1e-6)  # ... and not at all after it


def test_text_features_by_id_equal_per_row_gru() -> None:
    m = _model()
    obs = _obs(10, 4)
    by_id = m.text_features(obs.text, obs.text_id)
    by_row = m.text_features(obs.text)
    single = torch.cat([m.text_features(obs.text[i : i + 1]) for i in range(10)])
    assert torch.allclose(by_id, single, atol=1e-6) and torch.allclose(by_row, single, atol=1e-6)


def test_text_is_read_up_to_its_last_real_token() -> None:
    m = _model()
    row = torch.tensor([[5, 6, 7, 0, 0, 0, 0, 0]])
    short = torch.tensor([[5, 6, 7]])
    assert torch.allclose(m.text_features(row), m.text_features(short), atol=1e-6)
