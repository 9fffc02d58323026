"""Training, rollout and per-component figures: the real loop (Trainer.run) timed from its
log, collection alone, and where one update's time goes."""

from __future__ import annotations

import csv
import time
from pathlib import Path

import torch

from lgrl_trainer.rl.config import ModelConfig, TrainConfig
from lgrl_trainer.tools.bench.settings import BenchSettings, TrainFigures


def _train_config(s: BenchSettings, method: str, run_dir: Path, planner_url: str | None) -> TrainConfig:
    from lgrl_trainer.rl.config import PPOConfig

    updates = s.warmup_updates + max(1, -(-s.frames // (s.frames_per_update * s.repeats)))
    return TrainConfig(
        envs=[s.env], method=method, frames=updates * s.frames_per_update, num_envs=s.num_envs,
        rollout_len=s.rollout_len, seed=s.seed, run_dir=str(run_dir), planner_url=planner_url,
        threads=s.threads, ppo=PPOConfig(recurrence=s.recurrence), model=ModelConfig(text_layout=s.text_layout),
        parallel_branches=s.parallel_branches,
    )


def train_fps(s: BenchSettings, method: str, run_dir: Path, planner_url: str | None) -> TrainFigures:
    """The real loop (Trainer.run) for warm-up + measured updates; figures from its log.csv."""
    from lgrl_trainer.runs.checkpoint import new_run_id, write_run_file
    from lgrl_trainer.runs.train import Trainer

    cfg = _train_config(s, method, run_dir, planner_url)
    run_id = new_run_id()
    write_run_file(run_dir, run_id, cfg.to_dict())
    code = Trainer(cfg, run_id, resume=False, tensorboard=False).run()
    if code != 0:
        raise RuntimeError(f"the {method} training run exited with code {code} (see the log above)")
    with open(run_dir / "log.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    w = min(s.warmup_updates, len(rows) - 1)
    measured = rows[w:] if w > 0 else rows
    t0 = float(rows[w - 1]["time/elapsed_s"]) if w > 0 else 0.0
    f0 = int(rows[w - 1]["frames"]) if w > 0 else 0
    frames, seconds = int(rows[-1]["frames"]) - f0, float(rows[-1]["time/elapsed_s"]) - t0
    mean = lambda key: sum(float(r[key]) for r in measured) / len(measured)
    calls = sum(int(r["planner/calls"]) for r in measured)
    items = sum(int(r["planner/requests"]) for r in measured)
    vector_steps = len(measured) * s.rollout_len
    latency_ms = sum(float(r["planner/latency_ms"]) * int(r["planner/calls"]) for r in measured) / calls if calls else 0.0
    return TrainFigures(
        fps=frames / seconds, updates=len(measured), frames=frames, seconds=seconds,
        collect_s=mean("time/collect_s"), update_s=mean("time/update_s"),
        planner_calls_per_vector_step=calls / vector_steps, planner_items_per_vector_step=items / vector_steps,
        planner_latency_ms=latency_ms,
        success_rate=float(rows[-1]["charts/success_rate"]),
        planner_late_fraction=sum(int(r.get("planner/late") or 0) for r in measured) / items if items else 0.0,
    )


def combine(runs: list[TrainFigures]) -> TrainFigures:
    """One method's figures over several runs: FPS as all frames over all time, means weighted
    by updates (calls per vector step by vector steps, i.e. by updates too)."""
    updates = sum(r.updates for r in runs)
    frames, seconds = sum(r.frames for r in runs), sum(r.seconds for r in runs)
    weighted = lambda key: sum(getattr(r, key) * r.updates for r in runs) / updates
    calls = [r.planner_calls_per_vector_step * r.updates for r in runs]
    latency = sum(r.planner_latency_ms * c for r, c in zip(runs, calls)) / sum(calls) if sum(calls) else 0.0
    return TrainFigures(
        fps=frames / seconds, updates=updates, frames=frames, seconds=seconds, collect_s=weighted("collect_s"),
        update_s=weighted("update_s"), planner_calls_per_vector_step=weighted("planner_calls_per_vector_step"),
        planner_items_per_vector_step=weighted("planner_items_per_vector_step"), planner_latency_ms=latency,
        success_rate=runs[-1].success_rate,
        planner_late_fraction=sum(r.planner_late_fraction * r.planner_items_per_vector_step * r.updates for r in runs)
        / max(sum(r.planner_items_per_vector_step * r.updates for r in runs), 1e-12),
    )


def rollout_fps(s: BenchSettings, method: str, planner_url: str | None) -> float:
    """Collection alone in this process: the trainer's Collector, fixed weights, no update."""
    from lgrl_trainer.rl.buffer import RolloutBuffer
    from lgrl_trainer.rl.rollout import Collector, CollectorSpec, PlannerSpec
    from lgrl_trainer.runs.train import build_model

    cfg = _train_config(s, method, Path("unused"), planner_url)
    torch.manual_seed(s.seed)
    model = build_model(cfg)
    planner = PlannerSpec(planner_url, "bench-rollout") if planner_url else None
    collector = Collector(model, CollectorSpec(method, cfg.subgoals, s.seed, model.layout, cfg.ppo.gamma, planner))
    buf = RolloutBuffer(s.rollout_len, s.num_envs, cfg.model.max_text_tokens, model.memory_size)
    try:
        collector.set_env_ids([s.env] * s.num_envs)
        collector.collect(buf)  # warm-up
        t0 = time.perf_counter()
        for _ in range(s.rollouts):
            collector.collect(buf)
        return s.rollouts * s.frames_per_update / (time.perf_counter() - t0)
    finally:
        collector.close()


class _Timed:
    """Adds the wall time of every call of `obj.name` to `self.s` (an instance attribute shadows
    the method; `undo` removes it)."""

    def __init__(self, obj, name: str) -> None:
        self.obj, self.name, self.s = obj, name, 0.0
        inner = getattr(obj, name)

        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return inner(*args, **kwargs)
            finally:
                self.s += time.perf_counter() - t0

        setattr(obj, name, timed)

    def undo(self) -> None:
        delattr(self.obj, self.name)


def component_times(s: BenchSettings, rollouts: int = 4, updates: int = 3) -> dict[str, float]:
    """Where the time of one update's frames goes, in this process (seconds per update, base):
    collection = Minigrid's env.step (observation included) + policy inference + the rest
    (EnvSlots, buffer writes, sampling); the PPO update = model forward + Adam + the rest
    (losses, backward, gradient clipping, minibatch gathering)."""
    from lgrl_trainer.rl.buffer import RolloutBuffer
    from lgrl_trainer.rl.ppo import PPO
    from lgrl_trainer.rl.rollout import Collector, CollectorSpec
    from lgrl_trainer.runs.train import build_model

    cfg = _train_config(s, "base", Path("unused"), None)
    torch.manual_seed(s.seed)
    model = build_model(cfg)
    collector = Collector(model, CollectorSpec("base", cfg.subgoals, s.seed, model.layout, cfg.ppo.gamma, None))
    buf = RolloutBuffer(s.rollout_len, s.num_envs, cfg.model.max_text_tokens, model.memory_size)
    try:
        collector.set_env_ids([s.env] * s.num_envs)
        collector.collect(buf)
        steps = [_Timed(env, "step") for env in collector.slots.envs]
        forward = _Timed(model, "forward")
        t0 = time.perf_counter()
        for _ in range(rollouts):
            collector.collect(buf)
        collect_s = (time.perf_counter() - t0) / rollouts
        env_s, policy_s = sum(t.s for t in steps) / rollouts, forward.s / rollouts
        for t in (*steps, forward):
            t.undo()
    finally:
        collector.close()
    ppo = PPO(model, cfg.ppo)
    ppo.update(buf)
    seq, adam = _Timed(model, "forward_sequence"), _Timed(ppo.optimizer, "step")
    t0 = time.perf_counter()
    for _ in range(updates):
        ppo.update(buf)
    update_s = (time.perf_counter() - t0) / updates
    seq_s, adam_s = seq.s / updates, adam.s / updates
    seq.undo(), adam.undo()
    return {
        "collect_s": collect_s, "collect_env_step_s": env_s, "collect_policy_s": policy_s,
        "collect_rest_s": collect_s - env_s - policy_s,
        "update_s": update_s, "update_model_forward_s": seq_s, "update_adam_s": adam_s,
        "update_rest_s": update_s - seq_s - adam_s,
    }
