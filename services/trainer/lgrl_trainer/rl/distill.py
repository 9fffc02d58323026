"""Stage teachers: what a curriculum's policy was when it left each stage, to rehearse against.

Rehearsal alone puts the earlier stages' episodes back in the gradient, but their PPO signal is
weak once the policy has drifted off them: a GoTo stage lost to a policy that turns in place
pays nothing to learn from. So at each promotion the policy is copied and frozen as that stage's
teacher, and on every later rehearsal frame of the stage the update adds

    coef * KL(teacher(.|s) || policy(.|s))

to the PPO loss, averaged over all the minibatch's frames as the PPO terms are (policy cloning
on replayed experience, as in CLEAR, Rolnick et al. 2019; here on the rehearsal slots' fresh
rollouts). The teachers read the same rollout as the policy, with their own LSTM memory: it is
carried from one rollout to the next per slot, and the rollout's masks reset it where an episode
starts, as they do for the policy (a rebuild of the slots starts every episode).
"""

from __future__ import annotations

import copy
import logging

import torch

from lgrl_trainer.rl.buffer import RolloutBuffer
from lgrl_trainer.rl.model import ACModel, Obs

log = logging.getLogger(__name__)


class StageTeachers:
    def __init__(self, model: ACModel) -> None:
        self._template = model  # shape of every teacher (state dicts load into copies of it)
        self.teachers: dict[str, ACModel] = {}
        self._memory: torch.Tensor | None = None  # (N, memory_size): each slot's teacher memory

    def add(self, env_id: str, model: ACModel) -> None:
        """Freeze a copy of `model` as `env_id`'s teacher (a later promotion from it replaces it)."""
        self.teachers[env_id] = _frozen(copy.deepcopy(model))

    @torch.no_grad()
    def targets(self, buf: RolloutBuffer, env_ids: list[str]) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The teachers' log-probabilities (T, N, A) on the buffer's rollout and each slot's
        weight (N,): 1 where the slot's env has a teacher, else 0. None when no slot has one."""
        t, n = buf.steps, buf.num_envs
        if self._memory is None or self._memory.shape[0] != n:
            self._memory = torch.zeros(n, self._template.memory_size)
        weight = torch.tensor([float(e in self.teachers) for e in env_ids])
        if not weight.any():
            return None
        log_probs = torch.zeros(t, n, self._template.cfg.num_actions)
        for env_id, teacher in self.teachers.items():
            idx = torch.tensor([i for i, e in enumerate(env_ids) if e == env_id], dtype=torch.long)
            if idx.numel() == 0:
                continue
            memory = self._memory[idx]
            for step in range(t):
                memory = memory * buf.mask[step, idx].unsqueeze(1)
                obs = Obs(buf.image[step, idx], buf.text[step, idx], buf.text_id[step, idx])
                logits, _, memory = teacher(obs, memory)
                log_probs[step, idx] = torch.log_softmax(logits, dim=1)
            # The memory after the last step: the next rollout's first mask decides whether it carries.
            self._memory[idx] = memory
        return log_probs, weight

    def state_dict(self) -> dict[str, dict[str, torch.Tensor]]:
        return {env_id: teacher.state_dict() for env_id, teacher in self.teachers.items()}

    def load_state_dict(self, state: dict[str, dict[str, torch.Tensor]]) -> None:
        for env_id, weights in state.items():
            teacher = copy.deepcopy(self._template)
            teacher.load_state_dict(weights)
            self.teachers[env_id] = _frozen(teacher)
        log.info("stage teachers restored for %s", ", ".join(state) or "no stage")


def _frozen(teacher: ACModel) -> ACModel:
    for p in teacher.parameters():
        p.requires_grad_(False)
    return teacher.eval()


def distill_kl(all_log_probs: torch.Tensor, teacher_log_probs: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Mean over all frames of weight * KL(teacher || policy), from both sides' log-probabilities (B, A)."""
    kl = (teacher_log_probs.exp() * (teacher_log_probs - all_log_probs)).sum(1)
    return (weight * kl).mean()
