"""The actor-critic: the fused sequence path equals stepping, memory resets at episode starts,
the text GRU's de-duplication changes nothing, and both text layouts read what they should."""

from __future__ import annotations

import numpy as np
import pytest
import torch

torch.set_num_threads(1)  # two shared cores: more threads only contend

from lgrl_shared.vocab import VOCAB
from lgrl_trainer.rl.config import ModelConfig
from lgrl_trainer.rl.model import ACModel, Obs
from lgrl_trainer.rl.text_layout import TextLayout, encode_text

LAYOUTS = ["split", "joint"]


def _model(layout: str = "split", seed: int = 0, fusion: str = "concat") -> ACModel:
    torch.manual_seed(seed)
    return ACModel(ModelConfig(vocab_size=len(VOCAB), max_text_tokens=8, text_layout=layout, text_fusion=fusion))


def _obs(batch: int, seed: int, texts: int = 3) -> Obs:
    g = torch.Generator().manual_seed(seed)
    image = torch.randint(0, 11, (batch, 7, 7, 3), generator=g, dtype=torch.uint8)
    table = torch.randint(2, len(VOCAB), (texts, 8), generator=g)
    table[0, 2:4] = 0  # a short mission half ...
    table[0, 6:] = 0  # ... and a short subgoal half (a short joint row: ids after the first pad are ignored there)
    table[1, 4:] = 0  # an empty subgoal half
    ids = torch.randint(0, texts, (batch,), generator=g)
    return Obs(image, table[ids], ids)


def _gru_state(m: ACModel, ids: list[int]) -> torch.Tensor:
    """Reference: the GRU's final state over the given tokens, one row, no tricks."""
    out, _ = m.text_rnn(m.word_embedding(torch.tensor([ids])))
    return out[0, -1]


@pytest.mark.parametrize("layout", LAYOUTS)
def test_forward_shapes_and_memory_size(layout: str) -> None:
    m = _model(layout)
    logits, value, memory = m(_obs(5, 0), torch.zeros(5, m.memory_size))
    assert m.memory_size == 128
    assert m.text_dim == (256 if layout == "split" else 128)
    assert logits.shape == (5, 7) and value.shape == (5,) and memory.shape == (5, 128)


@pytest.mark.parametrize("fusion", ["concat", "film"])
@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("reset_at", [[], [(0, 2)], [(1, 1), (1, 3), (2, 0)]])
def test_sequence_path_equals_stepping(layout: str, reset_at: list[tuple[int, int]], fusion: str) -> None:
    m = _model(layout, fusion=fusion)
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


@pytest.mark.parametrize("layout", LAYOUTS)
def test_text_features_by_id_equal_per_row_gru(layout: str) -> None:
    m = _model(layout)
    obs = _obs(10, 4)
    by_id = m.text_features(obs.text, obs.text_id)
    by_row = m.text_features(obs.text)
    single = torch.cat([m.text_features(obs.text[i : i + 1]) for i in range(10)])
    assert torch.allclose(by_id, single, atol=1e-6) and torch.allclose(by_row, single, atol=1e-6)


def test_joint_reads_the_row_up_to_its_last_real_token() -> None:
    m = _model("joint")
    row = torch.tensor([[5, 6, 7, 0, 0, 0, 0, 0]])
    assert torch.allclose(m.text_features(row)[0], _gru_state(m, [5, 6, 7]), atol=1e-6)


def test_split_concatenates_the_mission_and_subgoal_states() -> None:
    m = _model("split")
    row = torch.tensor([[5, 6, 7, 0, 8, 9, 0, 0]])
    feat = m.text_features(row)[0]
    assert torch.allclose(feat[:128], _gru_state(m, [5, 6, 7]), atol=1e-6)
    assert torch.allclose(feat[128:], _gru_state(m, [8, 9]), atol=1e-6)


def test_split_empty_subgoal_reads_as_zeros_and_takes_no_gradient() -> None:
    m = _model("split")
    row = torch.tensor([[5, 6, 7, 0, 0, 0, 0, 0]])
    feat = m.text_features(row)[0]
    assert torch.allclose(feat[:128], _gru_state(m, [5, 6, 7]), atol=1e-6)
    assert torch.equal(feat[128:], torch.zeros(128))
    feat[128:].sum().backward()
    assert all(p.grad is None or not p.grad.any() for p in m.text_rnn.parameters())


def test_split_rejects_rows_of_another_length() -> None:
    with pytest.raises(ValueError, match="8 token ids"):
        _model("split").text_features(torch.tensor([[5, 6, 7]]))


def test_layout_rows_are_exact() -> None:
    mission, subgoal = "pick up the blue box", "open the blue door"
    split = TextLayout("split", 12).encode(mission, subgoal)
    assert np.array_equal(split, np.concatenate([encode_text(mission, 6), encode_text(subgoal, 6)]))
    assert split[5] == 0 and split[10:].tolist() == [0, 0]  # 5 + 4 tokens, each padded in its half
    assert np.array_equal(TextLayout("split", 12).encode(mission, "")[6:], np.zeros(6))
    joint = TextLayout("joint", 12).encode(mission, subgoal)
    assert np.array_equal(joint, encode_text(f"{mission} {subgoal}", 12))
    assert np.array_equal(TextLayout("joint", 12).encode(mission, ""), encode_text(mission, 12))


@pytest.mark.parametrize("kind, tokens, message", [("spilt", 8, "not one of"), ("split", 7, "even"), ("split", 0, "even")])
def test_layout_rejects_bad_settings(kind: str, tokens: int, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        TextLayout(kind, tokens)


def test_film_makes_the_image_features_depend_on_the_text() -> None:
    # Same images, two texts: with FiLM the LSTM's input differs; with concat it does not.
    obs = _obs(4, 3)
    other = Obs(obs.image, obs.text.flip(0))
    for fusion, differs in (("concat", False), ("film", True)):
        m = _model(fusion=fusion)
        with torch.no_grad():
            a = m._image_features(obs.image, m.text_features(obs.text))
            b = m._image_features(other.image, m.text_features(other.text))
        assert (not torch.allclose(a, b)) == differs, fusion


def test_unknown_text_fusion_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown text fusion"):
        _model(fusion="gated")
