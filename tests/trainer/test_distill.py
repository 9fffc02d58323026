"""Stage teachers (lgrl_trainer.rl.distill): the KL's maths, the teachers' memory across
rollouts, the loss term, and a curriculum run that keeps its teachers across a resume."""

from __future__ import annotations

import copy
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch

torch.set_num_threads(1)

from lgrl_trainer.rl.buffer import RolloutBuffer
from lgrl_trainer.rl.config import PPOConfig, TrainConfig
from lgrl_trainer.rl.distill import StageTeachers, distill_kl
from lgrl_trainer.rl.model import Obs
from lgrl_trainer.rl.ppo import PPO
from lgrl_trainer.rl.rollout import Collector, CollectorSpec
from lgrl_trainer.runs.train import build_model

DOOR, OBJ = "MiniGrid-GoToDoor-5x5-v0", "MiniGrid-GoToObject-6x6-N2-v0"


def test_kl_is_exact_and_weighted_per_frame() -> None:
    teacher = torch.log(torch.tensor([[0.5, 0.5], [0.9, 0.1]]))
    policy = torch.log(torch.tensor([[0.25, 0.75], [0.1, 0.9]]))
    kl0 = 0.5 * math.log(0.5 / 0.25) + 0.5 * math.log(0.5 / 0.75)
    kl1 = 0.9 * math.log(0.9 / 0.1) + 0.1 * math.log(0.1 / 0.9)
    assert float(distill_kl(policy, teacher, torch.tensor([1.0, 0.0]))) == pytest.approx(kl0 / 2)
    assert float(distill_kl(policy, teacher, torch.tensor([1.0, 1.0]))) == pytest.approx((kl0 + kl1) / 2)
    assert float(distill_kl(teacher, teacher, torch.ones(2))) == pytest.approx(0.0, abs=1e-7)


def _rollouts(n: int = 4, steps: int = 16, count: int = 2):
    """`count` consecutive rollouts of n GoToDoor/GoToObject slots (real envs, a random policy)."""
    torch.manual_seed(0)
    cfg = TrainConfig(curriculum=[DOOR, OBJ], curriculum_rehearsal=0.5, num_envs=n, rollout_len=steps,
                      method="lgrl", ppo=PPOConfig(batch_size=32))
    model = build_model(cfg)
    env_ids = [DOOR, DOOR, OBJ, OBJ]
    collector = Collector(model, CollectorSpec("lgrl", "full", 0, model.layout, cfg.ppo.gamma, _local_planner()))
    collector.set_env_ids(env_ids)
    bufs = []
    for _ in range(count):
        buf = RolloutBuffer(steps, n, cfg.model.max_text_tokens, model.memory_size)
        collector.collect(buf)
        bufs.append(buf)
    return cfg, model, env_ids, bufs


def _local_planner():
    from lgrl_trainer.rl.rollout import PlannerSpec

    return PlannerSpec(None, "test", 5.0, None)


def test_teacher_memory_carries_across_rollouts_and_resets_at_episode_starts() -> None:
    cfg, model, env_ids, bufs = _rollouts()
    teacher_model = build_model(cfg)  # other weights than the acting policy's
    teachers = StageTeachers(model)
    teachers.add(DOOR, teacher_model)
    got = [teachers.targets(b, env_ids) for b in bufs]
    assert all(w.tolist() == [1.0, 1.0, 0.0, 0.0] for _, w in got)
    # Reference: the teacher stepped over both rollouts in one go, memory reset by the masks.
    image = torch.cat([b.image for b in bufs]); text = torch.cat([b.text for b in bufs])
    mask = torch.cat([b.mask for b in bufs])
    memory = torch.zeros(2, model.memory_size)
    want = []
    with torch.no_grad():
        for t in range(image.shape[0]):
            memory = memory * mask[t, :2].unsqueeze(1)
            logits, _, memory = teacher_model(Obs(image[t, :2], text[t, :2]), memory)
            want.append(torch.log_softmax(logits, 1))
    want = torch.stack(want)
    assert torch.allclose(torch.cat([lp[:, :2] for lp, _ in got]), want, atol=1e-5)
    assert all(float(lp[:, 2:].abs().sum()) == 0.0 for lp, _ in got)
    # At least one episode ended inside the rollouts, so the masks did reset the memory somewhere.
    assert float(mask[1:, :2].min()) == 0.0


def test_no_teacher_for_any_slot_gives_no_targets() -> None:
    _, model, env_ids, bufs = _rollouts(count=1)
    teachers = StageTeachers(model)
    assert teachers.targets(bufs[0], env_ids) is None
    teachers.add("MiniGrid-KeyCorridorS3R1-v0", model)
    assert teachers.targets(bufs[0], env_ids) is None


def _taught_rollout():
    """One rollout and the targets of a GoToDoor teacher with other weights than the policy's."""
    cfg, model, env_ids, bufs = _rollouts(count=1)
    teachers = StageTeachers(model)
    teachers.add(DOOR, build_model(cfg))
    return cfg, model, bufs, teachers.targets(bufs[0], env_ids)


def test_loss_adds_coef_times_the_teachers_kl_on_the_weighted_frames() -> None:
    cfg, model, bufs, targets = _taught_rollout()
    ppo = PPO(model, cfg.ppo, distill_coef=0.5)
    gen = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    plain = next(bufs[0].minibatches(4, 32, 1, 0.99, 0.95, gen()))
    taught = next(bufs[0].minibatches(4, 32, 1, 0.99, 0.95, gen(), None, targets))
    with torch.no_grad():
        base, _ = ppo.loss(plain)
        loss, info = ppo.loss(taught)
        logits, _ = model.forward_sequence(taught.obs, taught.memory, taught.masks)
        own = torch.log_softmax(logits, 1)
    t = taught.teacher_log_probs
    kl = ((t.exp() * (t - own)).sum(1) * taught.distill_weight).mean()
    assert float(kl) > 0 and float(taught.distill_weight.sum()) > 0
    assert torch.allclose(loss, base + 0.5 * kl, atol=1e-6)
    assert torch.allclose(info["distill_kl"], kl)


def test_updates_with_the_teacher_pull_the_policy_towards_it() -> None:
    cfg, model, bufs, targets = _taught_rollout()
    before = _kl_on(bufs[0], model, targets)
    ppo = PPO(model, cfg.ppo, distill_coef=10.0)
    for _ in range(3):
        ppo.update(bufs[0], None, targets)
    assert _kl_on(bufs[0], model, targets) < 0.5 * before


def _kl_on(buf: RolloutBuffer, model, targets) -> float:
    batch = next(buf.minibatches(16, buf.steps * buf.num_envs, 1, 0.99, 0.95, torch.Generator().manual_seed(0), None, targets))
    with torch.no_grad():
        logits, _ = model.forward_sequence(batch.obs, batch.memory, batch.masks)
        return float(distill_kl(torch.log_softmax(logits, 1), batch.teacher_log_probs, batch.distill_weight))


def test_state_dict_round_trip() -> None:
    cfg, model, env_ids, bufs = _rollouts(count=1)
    teachers = StageTeachers(model)
    teachers.add(DOOR, build_model(cfg))
    again = StageTeachers(copy.deepcopy(model))
    again.load_state_dict(teachers.state_dict())
    a, b = teachers.targets(bufs[0], env_ids), again.targets(bufs[0], env_ids)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


def test_distill_needs_a_rehearsal_share() -> None:
    with pytest.raises(ValueError, match="--curriculum-distill must be >= 0 and needs a --curriculum-rehearsal share"):
        TrainConfig(curriculum=[DOOR, OBJ], curriculum_distill=1.0)
    with pytest.raises(ValueError, match="--curriculum-distill must be >= 0"):
        TrainConfig(curriculum=[DOOR, OBJ], curriculum_rehearsal=0.5, curriculum_distill=-1.0)


def test_rehearsal_closed_distill_needs_a_rate_and_teachers() -> None:
    base = dict(curriculum=[DOOR, OBJ], curriculum_rehearsal=0.5, curriculum_rehearsal_closed="distill")
    for extra in ({}, {"curriculum_rehearsal_after": 0.5}, {"curriculum_distill": 1.0}):
        with pytest.raises(ValueError, match="--curriculum-rehearsal-closed distill needs --curriculum-rehearsal-after"):
            TrainConfig(**base, **extra)
    with pytest.raises(ValueError, match="--curriculum-rehearsal-closed must be one of none, distill"):
        TrainConfig(curriculum=[DOOR, OBJ], curriculum_rehearsal_closed="kl")
    TrainConfig(**base, curriculum_rehearsal_after=0.5, curriculum_distill=1.0)


@pytest.mark.parametrize("closed", ["none", "distill"])
def test_before_rehearsal_opens_its_slots_are_distill_only_or_absent(tmp_path: Path, closed: str) -> None:
    from collections import Counter

    from lgrl_trainer.rl.vec_env import Episode
    from lgrl_trainer.runs.checkpoint import TrainState, save_checkpoint
    from lgrl_trainer.runs.train import Trainer

    cfg = TrainConfig(curriculum=[DOOR, OBJ], run_dir=str(tmp_path), num_envs=8, curriculum_window=4, curriculum_rehearsal=0.5,
                      curriculum_rehearsal_after=0.5, curriculum_distill=1.0, curriculum_rehearsal_closed=closed)
    model = build_model(cfg)
    save_checkpoint(tmp_path, model, PPO(model, cfg.ppo).optimizer, TrainState(frames=2048, update=2, stage=1))
    trainer = Trainer(cfg, "run-x", resume=True, tensorboard=False)
    closed_slots = trainer.slot_env_ids()
    if closed == "distill":
        assert Counter(closed_slots) == {DOOR: 4, OBJ: 4}
        assert trainer._ppo_weights(closed_slots).tolist() == [float(e == OBJ) for e in closed_slots]
    else:
        assert closed_slots == [OBJ] * 8 and trainer._ppo_weights(closed_slots) is None
    trainer.curriculum.record([Episode(OBJ, 0.9, 5, True, 1)] * 4)  # the stage pays: rehearsal opens, PPO on every slot
    open_slots = trainer.slot_env_ids()
    assert Counter(open_slots) == {DOOR: 4, OBJ: 4} and trainer._ppo_weights(open_slots) is None
    trainer.runlog.close()


TRAINER = [sys.executable, "-m", "lgrl_trainer.cli", "train", "--no-tensorboard"]


def test_a_run_with_distill_only_rehearsal_plays_the_left_stage_under_its_teacher(tmp_path: Path) -> None:
    # GoToObject never pays 0.99 in four updates, so rehearsal stays closed after the promotion:
    # GoToDoor goes on being played, under its teacher's KL only.
    run_dir = tmp_path / "closed"
    out = subprocess.run([*TRAINER, "--curriculum", "GoToDoor,GoToObject", "--curriculum-stage-frames", "512",
                          "--curriculum-rehearsal", "0.5", "--curriculum-rehearsal-after", "0.99", "--curriculum-distill", "1.0",
                          "--curriculum-rehearsal-closed", "distill", "--method", "lgrl", "--num-envs", "8", "--rollout-len", "64",
                          "--no-concurrent", "--frames", "2048", "--run-dir", str(run_dir)], capture_output=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert json.loads((run_dir / "run.json").read_text())["settings"]["curriculum_rehearsal_closed"] == "distill"
    assert b"rehearsal opens" not in out.stderr
    rows = (run_dir / "log.csv").read_text().splitlines()
    header = rows[0].split(",")
    col = lambda name: [r.split(",")[header.index(name)] for r in rows[1:]]  # noqa: E731
    kl, door = [float(k) for k in col("losses/distill_kl")], [int(n) for n in col(f"env/{DOOR}/episodes")]
    assert kl[0] == 0.0 and all(k > 0 for k in kl[1:])
    assert door[-1] > door[1] > 0  # GoToDoor episodes go on ending after the promotion


def test_curriculum_run_freezes_a_teacher_at_promotion_and_keeps_it_on_resume(tmp_path: Path) -> None:
    run_dir = tmp_path / "distill"
    common = ["--curriculum", "GoToDoor,GoToObject", "--curriculum-stage-frames", "512", "--curriculum-rehearsal", "0.5",
              "--curriculum-distill", "1.0", "--curriculum-final-threshold", "0.99", "--method", "lgrl",
              "--num-envs", "8", "--rollout-len", "64", "--no-concurrent", "--save-every", "1", "--run-dir", str(run_dir)]
    out = subprocess.run([*TRAINER, *common, "--frames", "2048"], capture_output=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert b"stage teacher for MiniGrid-GoToDoor-5x5-v0" in out.stderr
    assert json.loads((run_dir / "run.json").read_text())["settings"]["curriculum_distill"] == 1.0
    extra = torch.load(run_dir / "checkpoint.pt", weights_only=False)["extra"]
    assert list(extra["teachers"]) == [DOOR]
    frozen = extra["teachers"][DOOR]
    rows = (run_dir / "log.csv").read_text().splitlines()
    header = rows[0].split(",")
    kl = [float(r.split(",")[header.index("losses/distill_kl")]) for r in rows[1:]]
    assert kl[0] == 0.0 and all(k > 0 for k in kl[1:])  # the first update is before the promotion
    out = subprocess.run([*TRAINER, "--resume", "--frames", "3072", "--run-dir", str(run_dir), "--no-concurrent"],
                         capture_output=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert b"stage teachers restored for MiniGrid-GoToDoor-5x5-v0" in out.stderr
    after = torch.load(run_dir / "checkpoint.pt", weights_only=False)["extra"]["teachers"][DOOR]
    assert all(torch.equal(frozen[k], after[k]) for k in frozen)  # frozen: the resumed updates left it alone

    from lgrl_trainer.tools.transfer import slim_checkpoint

    assert slim_checkpoint(run_dir)
    assert "teachers" not in torch.load(run_dir / "checkpoint.pt", weights_only=False)["extra"]
