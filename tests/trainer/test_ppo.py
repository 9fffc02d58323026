"""PPO: the update path recomputes exactly what the rollout stored, and an update moves the
policy towards actions with positive advantage."""

from __future__ import annotations

import pytest
import torch

torch.set_num_threads(1)  # two shared cores: more threads only contend

from lgrl_trainer.rl.buffer import RolloutBuffer
from lgrl_trainer.rl.config import PPOConfig, TrainConfig
from lgrl_trainer.rl.ppo import PPO
from lgrl_trainer.rl.rollout import Collector, CollectorSpec
from lgrl_trainer.runs.train import build_model

ENVS = ["MiniGrid-DoorKey-5x5-v0", "MiniGrid-UnlockPickup-v0"]


def _collect(env_id: str, n: int = 4, steps: int = 32, seed: int = 0):
    torch.manual_seed(seed)
    cfg = TrainConfig(envs=[env_id], num_envs=n, rollout_len=steps, ppo=PPOConfig(batch_size=32))
    model = build_model(cfg)
    collector = Collector(model, CollectorSpec("base", "full", seed, model.layout, cfg.ppo.gamma, None))
    collector.set_env_ids([env_id] * n)
    buf = RolloutBuffer(steps, n, cfg.model.max_text_tokens, model.memory_size)
    collector.collect(buf)
    return cfg, model, buf


@pytest.mark.parametrize("env_id", ENVS)
def test_update_path_recomputes_the_behaviour_log_probs_and_values(env_id: str) -> None:
    cfg, model, buf = _collect(env_id)
    ppo = PPO(model, cfg.ppo)
    for batch in buf.minibatches(4, 32, 1, 0.99, 0.95, torch.Generator().manual_seed(0)):
        with torch.no_grad():
            logits, values = model.forward_sequence(batch.obs, batch.memory, batch.masks)
        log_probs = torch.log_softmax(logits, 1).gather(1, batch.actions[:, None]).squeeze(1)
        assert torch.allclose(log_probs, batch.old_log_probs, atol=1e-5)
        assert torch.allclose(values, batch.old_values, atol=1e-5)
        _, info = ppo.loss(batch)
        assert float(info["clip_fraction"]) == 0.0 and abs(float(info["approx_kl"])) < 1e-6


def test_episode_starts_reset_memory_in_rollouts() -> None:
    _, _, buf = _collect(ENVS[0], n=2, steps=256)  # DoorKey-5x5 times out after 250 steps
    assert (buf.mask[0] == 0).all()  # every env starts an episode
    ends = buf.done[:-1] == 1
    assert ends.any()
    assert torch.equal(buf.mask[1:][ends], torch.zeros(int(ends.sum())))


def test_update_raises_the_probability_of_advantaged_actions() -> None:
    cfg, model, buf = _collect(ENVS[0])
    favoured = 2
    # Rewards that pay only the favoured action: its advantage is positive.
    buf.reward.copy_((buf.action == favoured).float())
    with torch.no_grad():
        before = torch.softmax(model(_first_obs(buf), buf.memory[0])[0], 1)[:, favoured].mean()
    stats = PPO(model, cfg.ppo).update(buf)
    with torch.no_grad():
        after = torch.softmax(model(_first_obs(buf), buf.memory[0])[0], 1)[:, favoured].mean()
    assert after > before
    assert stats.entropy > 0 and stats.grad_norm > 0


@pytest.mark.parametrize("env_id", ENVS)
def test_parallel_branches_give_the_same_update(env_id: str) -> None:
    import copy

    cfg, model, buf = _collect(env_id)
    twin = copy.deepcopy(model)
    serial, parallel = PPO(model, cfg.ppo), PPO(twin, cfg.ppo, parallel_branches=True)
    assert parallel._pool is not None
    a, b = serial.update(buf), parallel.update(buf)
    parallel.close()
    assert vars(a) == pytest.approx(vars(b), rel=1e-5, abs=1e-7)
    for (name, p), q in zip(model.named_parameters(), twin.parameters()):
        assert torch.allclose(p, q, atol=1e-6), name


def test_parallel_branches_is_a_no_op_without_text() -> None:
    from lgrl_trainer.rl.model import ACModel

    cfg, model, _ = _collect(ENVS[0], n=1, steps=32)
    blind = ACModel(model.cfg, use_text=False)
    assert PPO(blind, cfg.ppo, parallel_branches=True)._pool is None


def _first_obs(buf: RolloutBuffer):
    from lgrl_trainer.rl.model import Obs

    return Obs(buf.image[0], buf.text[0])


@pytest.mark.parametrize(
    "kwargs,message",
    [
        ({"rollout_len": 10}, "multiple of recurrence"),
        ({"num_envs": 3, "rollout_len": 8}, "multiple of batch"),
        ({"method": "magic"}, "unknown method"),
        ({"envs": ["A", "B"], "env_weights": [1.0]}, "env-weights"),
    ],
)
def test_config_rejects_inconsistent_sizes(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        TrainConfig(**kwargs)


def test_per_slot_entropy_coefficients_weight_each_frames_entropy() -> None:
    cfg, model, buf = _collect(ENVS[0])
    ppo = PPO(model, cfg.ppo)
    coef = torch.tensor([0.0, 0.0, 0.5, 0.5])  # slots 0-1 get no bonus, slots 2-3 a large one
    plain = next(buf.minibatches(4, 32, 1, 0.99, 0.95, torch.Generator().manual_seed(0)))
    weighted = next(buf.minibatches(4, 32, 1, 0.99, 0.95, torch.Generator().manual_seed(0), coef))
    with torch.no_grad():
        logits, _ = model.forward_sequence(plain.obs, plain.memory, plain.masks)
        log_p = torch.log_softmax(logits, 1)
        entropies = -(log_p.exp() * log_p).sum(1)
        base_loss, info = ppo.loss(plain)
        loss, _ = ppo.loss(weighted)
    # The same loss but for the entropy term: cfg's coefficient on the mean against each frame's own.
    expected = base_loss + cfg.ppo.entropy_coef * entropies.mean() - (weighted.entropy_coef * entropies).mean()
    assert torch.allclose(loss, expected, atol=1e-6)
    assert torch.allclose(info["entropy"], entropies.mean())
    # Coefficients all equal to cfg's give the plain loss.
    same = next(buf.minibatches(4, 32, 1, 0.99, 0.95, torch.Generator().manual_seed(0),
                                torch.full((4,), cfg.ppo.entropy_coef)))
    with torch.no_grad():
        assert torch.allclose(ppo.loss(same)[0], base_loss, atol=1e-7)


@pytest.mark.parametrize("entropy_coef", [None, torch.tensor([0.01, 0.0, 0.5, 0.02])])
def test_ppo_terms_skip_distill_only_frames_and_are_ppo_on_the_others(entropy_coef) -> None:
    # A slot of weight 0 (a rehearsal slot under --curriculum-rehearsal-closed distill) adds
    # nothing to the policy, value and entropy terms, and the loss is then exactly PPO's on the
    # other frames alone: advantages normalised over them, every mean over them.
    cfg, model, buf = _collect(ENVS[0])
    ppo = PPO(model, cfg.ppo)
    keep = torch.tensor([1.0, 0.0, 1.0, 0.0])
    whole = next(buf.minibatches(4, 128, 1, 0.99, 0.95, torch.Generator().manual_seed(0), entropy_coef, None, keep))
    assert whole.ppo_weight is not None and whole.ppo_weight.sum() == 64
    kept = whole.ppo_weight.bool()
    with torch.no_grad():
        logits, values = model.forward_sequence(whole.obs, whole.memory, whole.masks)
    sub = whole._replace(obs=None, memory=None, masks=None, actions=whole.actions[kept], old_log_probs=whole.old_log_probs[kept],
                         old_values=whole.old_values[kept], advantages=whole.advantages[kept], returns=whole.returns[kept],
                         entropy_coef=None if entropy_coef is None else whole.entropy_coef[kept], ppo_weight=None)
    logits = logits.clone().requires_grad_()
    loss, info = ppo.loss_from_outputs(whole, logits, values)
    expected, expected_info = ppo.loss_from_outputs(sub, logits.detach()[kept], values[kept])
    assert torch.allclose(loss, expected, atol=1e-6)
    for k in ("policy_loss", "value_loss"):  # (the logged entropy, approx_kl, clip_fraction stay over all frames)
        assert torch.allclose(info[k], expected_info[k], atol=1e-6)
    loss.backward()
    assert logits.grad[~kept].abs().max() == 0 and logits.grad[kept].abs().max() > 0
    # All ones is the plain loss.
    ones = next(buf.minibatches(4, 128, 1, 0.99, 0.95, torch.Generator().manual_seed(0), entropy_coef, None, torch.ones(4)))
    plain = next(buf.minibatches(4, 128, 1, 0.99, 0.95, torch.Generator().manual_seed(0), entropy_coef))
    with torch.no_grad():
        assert torch.allclose(ppo.loss(ones)[0], ppo.loss(plain)[0], atol=1e-6)


@pytest.mark.parametrize("schedule, expected", [("constant", [1e-3, 1e-3, 1e-3, 1e-3]), ("linear", [1e-3, 7.5e-4, 2.5e-4, 0.0])])
def test_the_lr_schedule_is_a_function_of_the_frames_done(schedule: str, expected: list[float]) -> None:
    cfg = TrainConfig(envs=["MiniGrid-DoorKey-5x5-v0"], ppo=PPOConfig(lr=1e-3, lr_schedule=schedule))
    ppo = PPO(build_model(cfg), cfg.ppo)
    got = [ppo.lr_at(f, 4000) for f in (0, 1000, 3000, 5000)]
    assert got == pytest.approx(expected, abs=1e-15)
    ppo.set_lr(got[1])
    assert [g["lr"] for g in ppo.optimizer.param_groups] == [got[1]]


def test_an_unknown_lr_schedule_is_refused() -> None:
    with pytest.raises(ValueError, match="--lr-schedule must be one of constant, linear, got 'cosine'"):
        TrainConfig(ppo=PPOConfig(lr_schedule="cosine"))
