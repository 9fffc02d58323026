"""GAE against hand-computed values, and recurrent minibatches that keep whole chunks intact."""

from __future__ import annotations

import pytest
import torch

torch.set_num_threads(1)  # two shared cores: more threads only contend

from lgrl_trainer.rl.buffer import RolloutBuffer, compute_gae


def test_gae_matches_hand_computed_values() -> None:
    # gamma = lam = 0.5 keeps the numbers exact in binary floating point.
    # env 0: r = 1, 0, 2; V = 0.5, 1, 0; the episode ends at t=1; V(s_3) = 4
    #   t=2: delta = 2 + 0.5*4 - 0 = 4              A = 4
    #   t=1: delta = 0 - 1 = -1 (done: no bootstrap) A = -1
    #   t=0: delta = 1 + 0.5*1 - 0.5 = 1             A = 1 + 0.25*(-1) = 0.75
    # env 1: r = 0, 0, 1; V = 0; never done; V(s_3) = 2
    #   t=2: delta = 1 + 0.5*2 = 2 A = 2;  t=1: A = 0.25*2 = 0.5;  t=0: A = 0.25*0.5 = 0.125
    rewards = torch.tensor([[1.0, 0.0], [0.0, 0.0], [2.0, 1.0]])
    values = torch.tensor([[0.5, 0.0], [1.0, 0.0], [0.0, 0.0]])
    dones = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]])
    last = torch.tensor([4.0, 2.0])
    adv, ret = compute_gae(rewards, values, dones, last, gamma=0.5, lam=0.5)
    assert torch.equal(adv, torch.tensor([[0.75, 0.125], [-1.0, 0.5], [4.0, 2.0]]))
    assert torch.equal(ret, torch.tensor([[1.25, 0.125], [0.0, 0.5], [4.0, 2.0]]))


def test_gae_with_lambda_one_is_discounted_return_minus_value() -> None:
    g = torch.Generator().manual_seed(0)
    r, v = torch.rand(5, 1, generator=g), torch.rand(5, 1, generator=g)
    dones = torch.zeros(5, 1)
    last = torch.tensor([0.7])
    adv, ret = compute_gae(r, v, dones, last, gamma=0.9, lam=1.0)
    expected, acc = [], last[0]
    for t in reversed(range(5)):
        acc = r[t, 0] + 0.9 * acc
        expected.append(acc)
    assert torch.allclose(ret[:, 0], torch.stack(expected[::-1]), atol=1e-6)


@pytest.mark.parametrize("recurrence,batch", [(4, 16), (2, 8), (8, 16)])
def test_minibatches_are_whole_ordered_chunks_with_their_memory(recurrence: int, batch: int) -> None:
    steps, envs = 16, 3
    buf = RolloutBuffer(steps, envs, text_len=2, memory_size=2)
    t_idx = torch.arange(steps).float()[:, None].expand(steps, envs)
    n_idx = torch.arange(envs).float()[None, :].expand(steps, envs)
    buf.value.copy_(100 * n_idx + t_idx)  # identifies each frame
    buf.memory.copy_(torch.stack([n_idx, t_idx], dim=2))
    buf.mask[5, 1] = 0.0
    buf.image[..., 0] = (t_idx + 10 * n_idx).to(torch.uint8)[..., None, None]
    seen = []
    for b in buf.minibatches(recurrence, batch, epochs=1, gamma=0.99, lam=0.95, generator=torch.Generator().manual_seed(1)):
        chunks = b.old_values.reshape(-1, recurrence)
        assert b.memory.shape[0] == chunks.shape[0] == batch // recurrence
        for c in range(chunks.shape[0]):
            n, t0 = int(chunks[c, 0]) // 100, int(chunks[c, 0]) % 100
            # consecutive steps of one env, in order
            assert chunks[c].tolist() == [100 * n + t0 + j for j in range(recurrence)]
            assert t0 % recurrence == 0
            # the memory before the chunk's first step, and that chunk's own masks and images
            assert b.memory[c].tolist() == [n, t0]
            assert b.masks[c].tolist() == buf.mask[t0 : t0 + recurrence, n].tolist()
            imgs = b.obs.image.reshape(-1, recurrence, 7, 7, 3)[c, :, 0, 0, 0]
            assert imgs.tolist() == [t0 + j + 10 * n for j in range(recurrence)]
            seen.append((n, t0))
    assert sorted(seen) == sorted((n, t) for n in range(envs) for t in range(0, steps, recurrence))


def test_each_frame_carries_its_slots_entropy_coefficient() -> None:
    steps, envs, recurrence = 8, 3, 4
    buf = RolloutBuffer(steps, envs, text_len=2, memory_size=2)
    buf.value.copy_(torch.arange(envs).float()[None, :].expand(steps, envs))  # the slot, per frame
    coef = torch.tensor([0.001, 0.01, 0.5])
    batches = list(buf.minibatches(recurrence, 8, epochs=1, gamma=0.99, lam=0.95,
                                   generator=torch.Generator().manual_seed(0), entropy_coef=coef))
    for b in batches:
        assert torch.equal(b.entropy_coef, coef[b.old_values.long()])
    assert sum(len(b.entropy_coef) for b in batches) == steps * envs
    assert all(b.entropy_coef is None for b in buf.minibatches(recurrence, 8, 1, 0.99, 0.95))
