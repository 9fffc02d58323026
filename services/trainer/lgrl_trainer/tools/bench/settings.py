"""What one bench run measures with (BenchSettings) and one training measurement's figures."""

from __future__ import annotations

from dataclasses import dataclass

from lgrl_trainer.rl.config import ModelConfig, TrainConfig

DEFAULT_ENV = "MiniGrid-UnlockPickup-v0"


@dataclass
class BenchSettings:
    env: str = DEFAULT_ENV
    frames: int = 131_072
    """frames measured per method (base, lgrl), split over its repeats, warm-up updates excluded."""
    warmup_updates: int = 3
    """updates of each training run left out of its timing (collector start-up, first rollouts)."""
    num_envs: int = 64
    rollout_len: int = 32
    recurrence: int = 4
    raw_steps: int = 30_000
    """env steps of each raw measurement."""
    rollouts: int = 8
    """rollouts timed for each rollout-only figure (one more is run first as warm-up)."""
    repeats: int = 2
    """training runs per method, each of frames / repeats, in the order base lgrl lgrl base ...
    (ABBA), so that a load that drifts during the bench weighs on both methods alike."""
    threads: int = 1
    """torch threads per process, as the trainer's default."""
    seed: int = 1
    text_layout: str = ModelConfig.text_layout
    """how the policy's GRU reads mission and subgoal (the trainer's default; `joint` for comparison)."""
    parallel_branches: bool = TrainConfig.parallel_branches
    """the PPO update's text branch on a second thread (the trainer's default)."""
    planner_latency_ms: tuple[float, ...] = ()
    """planner delays (ms per request) to measure lgrl training at; 0 is loopback, the baseline."""
    latency_only: bool = False
    """measure only the planner-latency figures."""

    @property
    def frames_per_update(self) -> int:
        return self.num_envs * self.rollout_len


@dataclass
class TrainFigures:
    fps: float
    updates: int
    frames: int
    """measured frames (warm-up excluded), over all runs of the method."""
    seconds: float
    """wall time of the measured updates."""
    collect_s: float
    """mean rollout collection time per update (in the collector)."""
    update_s: float
    """mean PPO update time per update (in the learner)."""
    planner_calls_per_vector_step: float
    planner_items_per_vector_step: float
    planner_latency_ms: float
    """mean round trip of one planner call (one /v1/plan/batch request), as the collector saw it."""
    success_rate: float
    planner_late_fraction: float = 0.0
    """plan items whose answer missed its vector step's wait (the envs went on without it)."""
