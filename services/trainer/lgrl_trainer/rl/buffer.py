"""Rollout storage, GAE, and recurrent minibatches.

Layout: every tensor is (T, N, ...) with T steps of N envs. Step t stores the observation the
policy acted on, the memory *before* the step, and `mask[t]` = 0 when an episode starts at t
(so the memory is reset before it). `done[t]` = 1 when the episode ended at step t (terminated
or truncated). Truncation is bootstrapped by the rollout, which adds gamma * V(s_T) to the last
reward, so GAE treats both the same way.

The tensors can live in shared memory: a collector process fills one buffer while the learner
trains on another.
"""

from __future__ import annotations

from typing import Iterator, NamedTuple

import torch

from lgrl_trainer.rl.model import Obs


def compute_gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    dones: torch.Tensor,
    last_value: torch.Tensor,
    gamma: float,
    lam: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages and returns (both (T, N)) by generalised advantage estimation.

    delta_t = r_t + gamma (1 - d_t) V_{t+1} - V_t;  A_t = delta_t + gamma lam (1 - d_t) A_{t+1};
    returns = A + V. V_T is `last_value`, the value of the observation after the last step.
    """
    steps = rewards.shape[0]
    advantages = torch.zeros_like(rewards)
    next_adv = torch.zeros_like(last_value)
    next_value = last_value
    for t in reversed(range(steps)):
        not_done = 1.0 - dones[t]
        delta = rewards[t] + gamma * not_done * next_value - values[t]
        next_adv = delta + gamma * lam * not_done * next_adv
        advantages[t] = next_adv
        next_value = values[t]
    return advantages, advantages + values


class Batch(NamedTuple):
    """A minibatch of recurrence chunks; per-frame tensors are (C*R, ...) in chunk-major order."""

    obs: Obs
    memory: torch.Tensor  # (C, M): memory before each chunk's first step
    masks: torch.Tensor  # (C, R)
    actions: torch.Tensor
    old_log_probs: torch.Tensor
    old_values: torch.Tensor
    advantages: torch.Tensor
    returns: torch.Tensor
    entropy_coef: torch.Tensor | None = None  # per frame; None: PPOConfig.entropy_coef for all
    teacher_log_probs: torch.Tensor | None = None  # (C*R, A): a stage teacher's (lgrl_trainer.rl.distill)
    distill_weight: torch.Tensor | None = None  # per frame: 1 where a teacher's KL applies, else 0
    ppo_weight: torch.Tensor | None = None  # per frame: 1 where the PPO terms apply, 0 on distill-only frames; None: 1



class RolloutBuffer:
    def __init__(self, steps: int, num_envs: int, text_len: int, memory_size: int, image_shape: tuple[int, ...] = (7, 7, 3), shared: bool = False) -> None:
        self.steps, self.num_envs = steps, num_envs
        t, n = steps, num_envs
        self.image = torch.zeros((t, n, *image_shape), dtype=torch.uint8)
        self.text = torch.zeros((t, n, text_len), dtype=torch.int64)
        self.text_id = torch.zeros((t, n), dtype=torch.int64)  # equal ids <=> equal rows, within one buffer
        self.memory = torch.zeros((t, n, memory_size))
        self.mask = torch.ones((t, n))
        self.action = torch.zeros((t, n), dtype=torch.int64)
        self.log_prob = torch.zeros((t, n))
        self.value = torch.zeros((t, n))
        self.reward = torch.zeros((t, n))
        self.done = torch.zeros((t, n))
        self.last_value = torch.zeros(n)
        if shared:
            for tensor in self.tensors():
                tensor.share_memory_()

    def tensors(self) -> list[torch.Tensor]:
        return [self.image, self.text, self.text_id, self.memory, self.mask, self.action, self.log_prob, self.value, self.reward, self.done, self.last_value]

    def advantages(self, gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
        return compute_gae(self.reward, self.value, self.done, self.last_value, gamma, lam)

    def minibatches(
        self, recurrence: int, batch_size: int, epochs: int, gamma: float, lam: float, generator: torch.Generator | None = None,
        entropy_coef: torch.Tensor | None = None, teacher: tuple[torch.Tensor, torch.Tensor] | None = None,
        ppo_weight: torch.Tensor | None = None,
    ) -> Iterator[Batch]:
        """`epochs` passes of minibatches in random order; each is batch_size/recurrence whole chunks.

        A chunk is `recurrence` consecutive steps of one env, kept in order, with the memory the
        behaviour policy had before its first step. `entropy_coef` (one per env slot) goes with
        each frame of the slot's chunks, as does `teacher`'s weight (one per slot) with its
        log-probabilities (T, N, A) (StageTeachers.targets), and `ppo_weight` (one per slot: 0
        for a slot whose frames carry the teachers' KL only).
        """
        adv, ret = self.advantages(gamma, lam)
        per_env = self.steps // recurrence
        chunks = self.num_envs * per_env

        def by_chunk(x: torch.Tensor) -> torch.Tensor:
            # (T, N, ...) -> (N, T, ...) -> (chunks, R, ...): chunk c = n * per_env + k
            return x.transpose(0, 1).reshape(chunks, recurrence, *x.shape[2:])

        image, text, text_id = by_chunk(self.image), by_chunk(self.text), by_chunk(self.text_id)
        memory = by_chunk(self.memory)[:, 0]
        mask = by_chunk(self.mask)
        flat = [by_chunk(x) for x in (self.action, self.log_prob, self.value, adv, ret)]
        coef = None if entropy_coef is None else by_chunk(entropy_coef.expand(self.steps, self.num_envs))
        teach = None if teacher is None else (by_chunk(teacher[0]), by_chunk(teacher[1].expand(self.steps, self.num_envs)))
        weight = None if ppo_weight is None else by_chunk(ppo_weight.expand(self.steps, self.num_envs))
        per_batch = batch_size // recurrence
        for _ in range(epochs):
            order = torch.randperm(chunks, generator=generator)
            for start in range(0, chunks, per_batch):
                ids = order[start : start + per_batch]
                rows = lambda x: x[ids].reshape(-1, *x.shape[2:])  # noqa: E731
                yield Batch(Obs(rows(image), rows(text), rows(text_id)), memory[ids], mask[ids], *(rows(x) for x in flat),
                            None if coef is None else rows(coef), *((None, None) if teach is None else map(rows, teach)),
                            None if weight is None else rows(weight))
