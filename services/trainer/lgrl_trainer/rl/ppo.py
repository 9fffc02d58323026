"""The PPO update (Schulman et al. 2017) as the paper uses it: clipped ratio, clipped value loss,
entropy bonus, gradient-norm clipping, `epochs` passes over recurrent minibatches.

The ratio is taken against the behaviour policy's log-probabilities stored with the rollout, so
a rollout collected with slightly older weights (the concurrent collector) is still corrected.

The model has two independent branches, text (embedding + GRU) and image (ConvNet + LSTM), that
meet only at the heads. With `parallel_branches`, each minibatch runs the text branch, forward
and backward, on a second thread while this one runs the image branch: the heads read both
features as detached leaves, and once the loss's gradient has reached them each branch is
backpropagated on its own thread. The gradients are the same as one `loss.backward()` (each
parameter belongs to one branch); torch releases the GIL inside its kernels, so the two threads
use two cores when the collector leaves one free.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import torch
from torch import nn

from lgrl_trainer.rl.buffer import Batch, RolloutBuffer
from lgrl_trainer.rl.config import PPOConfig
from lgrl_trainer.rl.distill import distill_kl
from lgrl_trainer.rl.model import ACModel, Obs


@dataclass
class UpdateStats:
    policy_loss: float
    value_loss: float
    entropy: float
    approx_kl: float
    clip_fraction: float
    grad_norm: float
    distill_kl: float = 0.0


class PPO:
    def __init__(self, model: ACModel, cfg: PPOConfig, parallel_branches: bool = False, distill_coef: float = 0.0) -> None:
        self.model = model
        self.cfg = cfg
        self.distill_coef = distill_coef  # weight of the stage teachers' KL (lgrl_trainer.rl.distill)
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="text-branch") if parallel_branches and model.use_text else None
        # fused: one kernel for all parameters instead of a Python loop over them
        self.optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr, eps=cfg.adam_eps, fused=True)
        self.generator = torch.Generator().manual_seed(0)
        self._params = [p for p in model.parameters() if p.requires_grad]

    def lr_at(self, frames: int, budget: int) -> float:
        """The learning rate for an update that starts after `frames` of a `budget`."""
        if self.cfg.lr_schedule == "linear":
            return self.cfg.lr * max(0.0, 1.0 - frames / budget)
        return self.cfg.lr

    def set_lr(self, lr: float) -> None:
        for group in self.optimizer.param_groups:
            group["lr"] = lr

    def loss(self, batch: Batch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        logits, values = self.model.forward_sequence(batch.obs, batch.memory, batch.masks)
        return self.loss_from_outputs(batch, logits, values)

    def loss_from_outputs(
        self, batch: Batch, logits: torch.Tensor, values: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        cfg = self.cfg
        # Categorical's log_prob and entropy, written out: the distribution object validates
        # its arguments and normalises the logits again on every minibatch.
        all_log_probs = torch.log_softmax(logits, dim=1)
        log_probs = all_log_probs.gather(1, batch.actions.unsqueeze(1)).squeeze(1)
        entropies = -(all_log_probs.exp() * all_log_probs).sum(1)
        entropy = entropies.mean()
        # The PPO terms are means over the frames that carry them (all, unless some are
        # distill-only): on those frames alone they are exactly PPO's.
        keep = batch.ppo_weight
        kept = None if keep is None else keep.sum()  # frames that carry the PPO terms
        mean = torch.mean if keep is None else (lambda x: (keep * x).sum() / kept.clamp(min=1.0))
        if batch.entropy_coef is None and keep is None:
            entropy_bonus = cfg.entropy_coef * entropy
        else:
            entropy_bonus = mean((cfg.entropy_coef if batch.entropy_coef is None else batch.entropy_coef) * entropies)

        adv = batch.advantages
        if cfg.norm_adv:
            if keep is None:
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            else:  # over the kept frames, Bessel-corrected as torch.std
                centred = adv - mean(adv)
                adv = centred / (((keep * centred.pow(2)).sum() / (kept - 1).clamp(min=1.0)).sqrt() + 1e-8)
        log_ratio = log_probs - batch.old_log_probs
        ratio = log_ratio.exp()
        surrogate = torch.min(ratio * adv, ratio.clamp(1 - cfg.clip, 1 + cfg.clip) * adv)
        policy_loss = -mean(surrogate)

        clipped_values = batch.old_values + (values - batch.old_values).clamp(-cfg.clip, cfg.clip)
        value_loss = mean(torch.max((values - batch.returns).pow(2), (clipped_values - batch.returns).pow(2)))

        loss = policy_loss + cfg.value_coef * value_loss - entropy_bonus
        extra = {}
        if batch.teacher_log_probs is not None and self.distill_coef > 0:
            kl = distill_kl(all_log_probs, batch.teacher_log_probs, batch.distill_weight)
            loss = loss + self.distill_coef * kl
            extra["distill_kl"] = kl.detach()
        with torch.no_grad():
            info = extra | {
                "policy_loss": policy_loss.detach(),
                "value_loss": value_loss.detach(),
                "entropy": entropy.detach(),
                "approx_kl": ((ratio - 1) - log_ratio).mean(),
                "clip_fraction": ((ratio - 1).abs() > cfg.clip).float().mean(),
            }
        return loss, info

    def update(self, buffer: RolloutBuffer, entropy_coef: torch.Tensor | None = None,
               teacher: tuple[torch.Tensor, torch.Tensor] | None = None,
               ppo_weight: torch.Tensor | None = None) -> UpdateStats:
        """One PPO update on the buffer's rollout; `entropy_coef`: one coefficient per env slot in
        place of cfg.entropy_coef (PPOConfig.entropy_coef_env); `teacher`: the stage teachers'
        targets on this rollout (StageTeachers.targets), pulled towards with `distill_coef`;
        `ppo_weight`: one per slot, 0 where the slot's frames carry the teachers' KL only."""
        cfg = self.cfg
        sums: dict[str, torch.Tensor] = {}
        grad_norms = []
        count = 0
        batches = buffer.minibatches(cfg.recurrence, cfg.batch_size, cfg.epochs, cfg.gamma, cfg.gae_lambda, self.generator,
                                     entropy_coef, teacher, ppo_weight)
        for batch in batches:
            self.optimizer.zero_grad(set_to_none=True)
            info = self._backward(batch)
            grad_norms.append(nn.utils.clip_grad_norm_(self._params, cfg.max_grad_norm, foreach=True))
            self.optimizer.step()
            for k, v in info.items():
                sums[k] = sums.get(k, 0) + v
            count += 1
        # One synchronisation at the end instead of an .item() per minibatch.
        means = {k: float(v) / count for k, v in sums.items()}
        return UpdateStats(grad_norm=float(torch.stack(grad_norms).mean()), **means)

    def _backward(self, batch: Batch) -> dict[str, torch.Tensor]:
        """The minibatch's loss, backpropagated into the parameters' .grad; its info."""
        if self._pool is None:
            loss, info = self.loss(batch)
            loss.backward()
            return info
        model = self.model
        text_future = self._pool.submit(_text_branch, model, batch.obs)
        memory_out = model.memory_features(batch.obs, batch.memory, batch.masks)
        text_feat = text_future.result()
        memory_leaf = memory_out.detach().requires_grad_()
        text_leaf = text_feat.detach().requires_grad_()
        loss, info = self.loss_from_outputs(batch, *model.heads(memory_leaf, text_leaf))
        loss.backward()  # the heads only: their parameters and the two leaves
        text_future = self._pool.submit(text_feat.backward, text_leaf.grad)
        memory_out.backward(memory_leaf.grad)
        text_future.result()
        return info

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()


def _text_branch(model: ACModel, obs: Obs) -> torch.Tensor:
    # Grad mode is per thread; this one must record the graph the backward will walk.
    with torch.enable_grad():
        return model.text_features(obs.text, obs.text_id)
