"""The experiments' fixed figures (envs, budgets, the paper's Table 2) and one invocation's Settings."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from lgrl_trainer.rl.config import METHODS, resolve_env_id
from lgrl_trainer.tools.ray_tasks import RayTasks

KEYCORRIDOR_CURRICULUM = ("GoToDoor", "GoToObject", "KeyCorridorS3R1", "KeyCorridorS3R2", "KeyCorridorS3R3")
# Evaluation envs of paper Table 2, by the short name used in file names and tables.
TABLE2_ENVS: dict[str, str] = {
    "KeyCorridorS3R3": "MiniGrid-KeyCorridorS3R3-v0",
    "GoToObj": "BabyAI-GoToObj-v0",
    "UnlockPickup": "MiniGrid-UnlockPickup-v0",
}
# The curriculum's first two stages, evaluated again after the whole curriculum (rule subgoals):
# what the agent kept of them. The KeyCorridor stages' plans are made of open / pick up / drop, so
# "go to" (all of GoToObj) is practised only there.
RETENTION_ENVS: dict[str, str] = {short: resolve_env_id(short) for short in KEYCORRIDOR_CURRICULUM[:2]}
# Paper Table 2 (Yang, Liu, Li 2025): (success rate, average steps) over 1000 episodes.
PAPER_TABLE2: dict[str, dict[str, tuple[float, float]]] = {
    "KeyCorridorS3R3": {"base": (0.925, 97.26), "reasoning-only": (0.955, 85.53), "lgrl": (0.974, 79.78), "no-guidance": (0.936, 94.51)},
    "GoToObj": {"base": (1.000, 6.87), "reasoning-only": (1.000, 6.09), "lgrl": (1.000, 5.76), "no-guidance": (1.000, 6.26)},
    "UnlockPickup": {"base": (0.822, 43.32), "reasoning-only": (0.856, 36.71), "lgrl": (0.871, 33.67), "no-guidance": (0.837, 40.10)},
}
CONVERGENCE_TASKS: dict[str, list[str]] = {
    "unlockpickup": ["--env", resolve_env_id("UnlockPickup")],
    "mixed": ["--env", f"{resolve_env_id('UnlockPickup')},{resolve_env_id('GoToObject')}", "--env-weights", "1,3"],
}
BACKENDS = ("rule", "noisy-rule")

# The real budgets (defaults) and the --small ones.
KEYCORRIDOR_FRAMES = 10_000_000
"""per method, the whole curriculum; a run stops earlier once S3R3 reaches the threshold."""
KEYCORRIDOR_THRESHOLD = 0.95
"""rolling success (200 episodes) that promotes a stage and ends the run on S3R3; above the
trainer's 0.9 so that the final agent is trained towards the paper's 0.97, not stopped at 0.9."""
KEYCORRIDOR_STAGE_FRAMES = 2_000_000
"""frames after which a stage is promoted below the threshold: the budget over the five stages.
Without it the lgrl run spent 3.7M frames on GoToObject, climbing from 0.5 (two objects: the agent
went to either) to 0.88, and S3R3, the stage evaluated, might not have been reached within the
budget. The last stage has no cap: it keeps whatever the earlier stages left."""
EXPERIMENT_TEXT_LAYOUT = "joint"
"""The policy's text layout in every experiment run. The experiments began before the trainer's
default became `split` (lgrl_trainer.rl.text_layout), and their finished runs are `joint`; all the
methods of one table keep one model."""
CONVERGENCE_FRAMES = 2_000_000
"""per run (task x method x seed)."""
NOISY_ERROR_RATE = 0.2
ROBUSTNESS_RATES = (0.0, 0.1, 0.2, 0.4)
EPISODES = 1000
SMALL_FRAMES = 2048
SMALL_EPISODES = 10
SMALL_TRAIN_ARGS = ["--num-envs", "8", "--rollout-len", "32", "--no-concurrent", "--save-every", "1", "--no-tensorboard"]
KEYCORRIDOR_SEED = 1
DONE_FILE = "done.json"
# The log's rolling window (the trainer's --curriculum-window default): before it is full, one
# lucky episode reads as 1.0 success.
ROLLING_WINDOW = 200


class ExperimentError(RuntimeError):
    """Something the experiment cannot go on without; the message says what to do."""


# --- settings -----------------------------------------------------------------------------------


@dataclass
class Settings:
    """One experiment invocation's settings, derived once from the command line."""

    results: Path
    runs: Path
    frames: int
    episodes: int
    methods: list[str]
    seeds: list[int]
    jobs: int | None
    small: bool
    dry_run: bool
    publish_only: bool
    curriculum_threshold: float
    curriculum_stage_frames: int
    noisy_error_rate: float
    error_rates: list[float]
    tasks: list[str]
    eval_batch: int | None = None
    """`eval --batch` for every evaluation; None: 1 for Table 2 and robustness, MIXED_EVAL_BATCH for mixed."""
    ray_address: str | None = None
    """a running Ray cluster; None: a local Ray instance."""
    task_cpus: float = 1.0
    """CPUs each training run or evaluation declares to Ray."""
    planner_url: str | None = None
    """a planner (or comma-separated replicas) every task uses, instead of one started on loopback."""

    def tasks_runner(self, jobs: int | None = None) -> RayTasks:
        # Locally --jobs defaults to one task per core here; on a cluster Ray's CPU count decides.
        jobs = jobs if jobs is not None else self.jobs if self.jobs is not None else None if self.ray_address else 2
        return RayTasks(jobs, address=self.ray_address, task_cpus=self.task_cpus, dry_run=self.dry_run)

    @property
    def train_extra(self) -> list[str]:
        return ["--threads", "1", "--text-layout", EXPERIMENT_TEXT_LAYOUT, *(SMALL_TRAIN_ARGS if self.small else [])]

    @property
    def plot_min_episodes(self) -> int:
        """Curves start once the log's window is full; --small runs never fill it."""
        return 0 if self.small else ROLLING_WINDOW


def settings_from_args(args: argparse.Namespace, default_frames: int) -> Settings:
    small = args.small
    root = Path("runs/small") if small else Path(".")
    methods = args.methods or list(METHODS)
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ExperimentError(f"unknown method(s) {unknown}; choose from {', '.join(METHODS)}")
    if args.jobs is not None and args.jobs < 1:
        raise ExperimentError(f"--jobs must be >= 1, got {args.jobs}")
    if args.task_cpus <= 0:
        raise ExperimentError(f"--task-cpus must be > 0, got {args.task_cpus:g}")
    if args.eval_batch is not None and args.eval_batch < 1:
        raise ExperimentError(f"--eval-batch must be at least 1, got {args.eval_batch}")
    if args.seeds and args.experiment != "convergence":
        raise ExperimentError(f"--seeds is for convergence; {args.experiment} uses the seed-{KEYCORRIDOR_SEED} keycorridor runs "
                              "(one agent per method, as the paper's Table 2)")
    tasks = args.tasks or list(CONVERGENCE_TASKS)
    if [t for t in tasks if t not in CONVERGENCE_TASKS]:
        raise ExperimentError(f"unknown task(s) in {tasks}; choose from {', '.join(CONVERGENCE_TASKS)}")
    return Settings(
        results=args.results_dir or root / "results",
        runs=args.runs_dir or root / "runs",
        frames=args.frames or (SMALL_FRAMES if small else default_frames),
        episodes=args.episodes or (SMALL_EPISODES if small else EPISODES),
        methods=methods,
        seeds=args.seeds or ([1, 2] if small else [1, 2, 3]),
        jobs=args.jobs,
        small=small,
        dry_run=args.dry_run,
        publish_only=args.publish_only,
        curriculum_threshold=args.curriculum_threshold,
        curriculum_stage_frames=(args.curriculum_stage_frames if args.curriculum_stage_frames is not None
                                 else 0 if small else KEYCORRIDOR_STAGE_FRAMES),
        noisy_error_rate=args.noisy_error_rate,
        error_rates=args.error_rates or list(ROBUSTNESS_RATES),
        tasks=tasks,
        eval_batch=args.eval_batch,
        ray_address=args.ray_address,
        task_cpus=args.task_cpus,
        planner_url=args.planner_url,
    )
