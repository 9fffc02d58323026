"""The paper's experiments as resumable commands (issue 6): one command per experiment.

    python -m lgrl_trainer.experiments keycorridor [--frames 10000000] [--episodes 1000]
    python -m lgrl_trainer.experiments convergence [--frames 2000000] [--seeds 1,2,3]
    python -m lgrl_trainer.experiments robustness  [--error-rates 0,0.1,0.2,0.4] [--episodes 1000]
    python -m lgrl_trainer.experiments table       (re-render results/keycorridor/table.md)

Every command is resumable: rerun it and each unfinished training run continues from its last
checkpoint (`lgrl-trainer train --resume`), finished runs are skipped (a `done.json` beside the
checkpoint, written when `train` exits 0 with at least the requested budget), and evaluations
whose JSON exists are skipped. Each command starts its own `lgrl-planner serve` on loopback (a
free port, data under the runs dir) and stops it at the end. Weights and logs of the runs live
under `runs/<experiment>/` (not committed); what is published goes to `results/<experiment>/`.
`--publish-only` (keycorridor, convergence) publishes the runs as they stand, finished or not,
without training or evaluating: interim results of an experiment that spans sessions.

Trainings and evaluations run as Ray tasks (lgrl_trainer.tools.ray_tasks): a local Ray instance, or a
running cluster with `--ray-address ADDRESS` (then `--planner-url` names a planner the cluster's
hosts reach). Results land in the same places either way.

`--small` shrinks everything (a few thousand frames, 10 episodes, small rollouts) and, unless
told otherwise, writes under `runs/small/`: the plumbing test, never a result.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path


from lgrl_trainer.planning.planner_process import PlannerProcess, PlannerStartError, console_script
from lgrl_trainer.rl.config import METHODS, resolve_env_id
from lgrl_trainer.runs.run_log import complete_text, read_rows, training_seconds
from lgrl_trainer.tools.ray_tasks import RayTasks

log = logging.getLogger(__name__)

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


# --- the planner --------------------------------------------------------------------------------


def _console_script(name: str) -> str:
    try:
        return console_script(name)
    except FileNotFoundError as exc:
        raise ExperimentError(str(exc)) from exc


@contextmanager
def planner_server(data_dir: Path, noisy_error_rate: float, ready_timeout_s: float = 90.0) -> Iterator[str]:
    """`lgrl-planner serve` (rule backend; noisy-rule at `noisy_error_rate` for requests that name
    it) on a free loopback port; yields its URL and stops it on exit."""
    planner = PlannerProcess(
        data_dir, env={"LGRL_PLANNER_NOISY_ERROR_RATE": repr(float(noisy_error_rate))}, ready_timeout_s=ready_timeout_s
    )
    try:
        planner.start()
    except PlannerStartError as exc:
        raise ExperimentError(str(exc)) from exc
    try:
        log.info("planner at %s (noisy-rule error rate %g, data %s)", planner.url, noisy_error_rate, data_dir)
        yield planner.url
    finally:
        planner.stop()


def planner_for(s: "Settings", data_dir: Path, noisy_error_rate: float, needed: bool = True):
    """The experiment's planner; none when nothing is left to run, nor for a dry run (which
    prints its commands with a placeholder URL)."""
    if s.dry_run or not needed:
        return nullcontext(s.planner_url or "http://127.0.0.1:PORT")
    if s.planner_url:
        return nullcontext(s.planner_url)
    return planner_server(data_dir, noisy_error_rate)


# --- tasks: training runs and evaluations -------------------------------------------------------


def _trainer_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "lgrl_trainer.cli", "--log-level", "WARNING", *args]


def _read_json(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.exists() else None


def _write_json(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    tmp.replace(path)


def _log_rows(run_dir: Path) -> list[dict[str, str]]:
    path = run_dir / "log.csv"
    return read_rows(path) if path.exists() else []


@dataclass
class TrainRun:
    """One `lgrl-trainer train` run of an experiment; `args` are its options less run dir and budget."""

    label: str
    run_dir: Path
    args: list[str]
    frames: int

    @property
    def done(self) -> bool:
        marker = _read_json(self.run_dir / DONE_FILE)
        if marker is None:
            return False
        # A run that stopped before its budget (curriculum finished, target reached) is done for
        # any budget; otherwise a larger budget continues it.
        return marker["frames_trained"] < marker["frames_budget"] or marker["frames_budget"] >= self.frames

    ready = True  # a training run waits for nothing

    def prepare(self) -> None:
        if not (self.run_dir / "checkpoint.pt").exists() and (self.run_dir / "run.json").exists():
            # Killed before its first checkpoint: nothing to resume, so start it again.
            log.warning("%s: run.json without a checkpoint; starting the run afresh", self.run_dir)
            for name in ("run.json", "log.csv"):
                (self.run_dir / name).unlink(missing_ok=True)

    def argv(self, planner_url: str) -> list[str]:
        resume = ["--resume"] if (self.run_dir / "checkpoint.pt").exists() else []
        return _trainer_cmd("train", *self.args, "--frames", str(self.frames), "--run-dir", str(self.run_dir),
                            "--planner-url", planner_url, *resume)

    @property
    def log_file(self) -> Path:
        return self.run_dir / "train.log"

    def finished(self, returncode: int, wall_s: float) -> None:
        info = _read_json(self.run_dir / "driver.json") or {"wall_s": 0.0, "invocations": 0}
        info = {"wall_s": info["wall_s"] + wall_s, "invocations": info["invocations"] + 1, "last_exit": returncode}
        _write_json(self.run_dir / "driver.json", info)
        if returncode == 0:
            rows = _log_rows(self.run_dir)
            row = rows[-1] if rows else {}
            _write_json(self.run_dir / DONE_FILE, {
                "frames_budget": self.frames,
                "frames_trained": int(row.get("frames", 0)),
                "stage": int(row.get("charts/stage", 0)),
                "env": row.get("charts/env", ""),
                "success_rate": float(row.get("charts/success_rate", 0.0)),
                "wall_s": round(training_seconds(rows), 1),
            })

    def status(self, rows: list[dict[str, str]] | None = None) -> dict:
        """`rows`: the run's log rows, when the caller has read them already."""
        rows = _log_rows(self.run_dir) if rows is None else rows
        row = rows[-1] if rows else {}
        return {"run": self.label, "run_dir": str(self.run_dir), "frames_budget": self.frames,
                "frames_trained": int(row.get("frames", 0)), "done": self.done,
                "stage": int(row.get("charts/stage", 0)), "last_env": row.get("charts/env", ""),
                "rolling_success_rate": float(row.get("charts/success_rate", 0.0)),
                "wall_s": round(training_seconds(rows), 1)}


@dataclass
class EvalBatch:
    """`lgrl-trainer eval` of one checkpoint with one backend on several envs, one JSON per env."""

    label: str
    checkpoint: Path
    envs: dict[str, str]
    """output JSON path -> env id."""
    backend: str
    episodes: int
    extra: dict = field(default_factory=dict)
    """added to every JSON (method, error rate, ...)."""
    seed: int = 0
    after: TrainRun | None = None
    """the training run that makes the checkpoint, when it is part of the same experiment."""
    batch: int = 1
    """episodes in lockstep (`eval --batch`), also written into each JSON; 1 for the Table 2
    evaluations, made one at a time."""

    @property
    def ready(self) -> bool:
        return self.after is None or self.after.done

    @property
    def pending(self) -> dict[str, str]:
        """Envs without a JSON, or whose JSON evaluated another checkpoint (the run trained on)."""
        trained = (_read_json(self.checkpoint / DONE_FILE) or {}).get("frames_trained")
        return {out: env for out, env in self.envs.items()
                if (old := _read_json(Path(out))) is None or old.get("frames_trained") != trained}

    @property
    def done(self) -> bool:
        # Not while its run has training to do: the JSONs may be of the checkpoint it resumes from.
        return self.ready and not self.pending

    @property
    def _tmp(self) -> Path:
        return Path(next(iter(self.envs))).parent / f".{self.label.replace('/', '_')}.eval.json"

    @property
    def log_file(self) -> Path:
        return Path(next(iter(self.envs))).parent / "eval.log"

    def prepare(self) -> None:
        Path(next(iter(self.envs))).parent.mkdir(parents=True, exist_ok=True)

    def argv(self, planner_url: str) -> list[str]:
        envs = ",".join(self.pending.values())
        return _trainer_cmd("eval", "--checkpoint", str(self.checkpoint), "--env", envs, "--episodes", str(self.episodes),
                            "--seed", str(self.seed), "--planner-url", planner_url, "--backend", self.backend,
                            "--json", str(self._tmp), *(["--batch", str(self.batch)] if self.batch > 1 else []))

    def finished(self, returncode: int, wall_s: float) -> None:
        if returncode != 0:
            return
        data = json.loads(self._tmp.read_text())
        by_env = {r["env"]: r for r in data.get("results", [data])}
        trained = _read_json(self.checkpoint / DONE_FILE) or {}
        for out, env in self.pending.items():
            _write_json(Path(out), {**by_env[env], **self.extra, "batch": self.batch, "checkpoint": str(self.checkpoint),
                                    "frames_trained": trained.get("frames_trained")})
        self._tmp.unlink()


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


# --- keycorridor (paper 4.4) --------------------------------------------------------------------


def keycorridor_runs(s: Settings, seed: int = KEYCORRIDOR_SEED) -> list[TrainRun]:
    stages = ",".join(KEYCORRIDOR_CURRICULUM)
    return [
        TrainRun(f"keycorridor/{m}", s.runs / "keycorridor" / m,
                 ["--curriculum", stages, "--curriculum-threshold", str(s.curriculum_threshold),
                  "--curriculum-stage-frames", str(s.curriculum_stage_frames), "--method", m,
                  "--seed", str(seed), *s.train_extra], s.frames)
        for m in s.methods
    ]


def keycorridor_evals(s: Settings, runs: list[TrainRun]) -> list[EvalBatch]:
    out = s.results / "keycorridor" / "eval"
    batch = s.eval_batch or 1
    batches = []
    for run in runs:
        method = run.run_dir.name
        for backend in BACKENDS:
            extra = {"method": method, "experiment": "keycorridor"}
            if backend == "noisy-rule":
                extra["noisy_error_rate"] = s.noisy_error_rate
            envs = {str(out / f"{method}_{short}_{backend}.json"): env for short, env in TABLE2_ENVS.items()}
            batches.append(EvalBatch(f"eval/{method}/{backend}", run.run_dir, envs, backend, s.episodes, extra,
                                     after=run, batch=batch))
        kept = {str(out / f"{method}_{short}_rule.json"): env for short, env in RETENTION_ENVS.items()}
        batches.append(EvalBatch(f"eval/{method}/retention", run.run_dir, kept, "rule", s.episodes,
                                 {"method": method, "experiment": "keycorridor", "retention": True}, after=run, batch=batch))
    return batches


def run_keycorridor(s: Settings) -> int:
    runs = keycorridor_runs(s)
    results = s.results / "keycorridor"
    # Each method's evaluations follow its training run in the queue: they start as soon as it
    # is done, before the next method's training, so results come in method by method.
    tasks = [t for run in runs for t in (run, *keycorridor_evals(s, [run]))]
    needed = any(not t.done for t in tasks)
    failed: list[str] = []
    if not s.publish_only:
        with planner_for(s, s.runs / "keycorridor" / "planner-data", s.noisy_error_rate, needed) as url:
            failed = s.tasks_runner().run(tasks, url)
    if s.dry_run:
        return 0
    csvs = _publish_logs(runs, results, lambda r: f"{r.run_dir.name}.csv")
    if csvs:
        _plot_curves(results, {Path(c).stem: [Path(c)] for c in csvs}, "KeyCorridor curriculum", s.plot_min_episodes)
    logs = [_log_rows(r.run_dir) for r in runs]
    budget = _budget(s, runs, logs) | {"stage_frames": s.curriculum_stage_frames}
    for rows, status in zip(logs, budget["runs"]):
        status["stages"] = stage_summary(rows, s.curriculum_threshold)
    write_keycorridor_table(results, s.noisy_error_rate, budget=budget)
    return _finish("keycorridor", failed, runs, results, s.publish_only, evals=[t for t in tasks if isinstance(t, EvalBatch)])


def _budget(s: Settings, runs: list[TrainRun], logs: list[list[dict[str, str]]]) -> dict:
    return {"frames_per_run": s.frames, "episodes": s.episodes, "small": s.small,
            "runs": [r.status(rows) for r, rows in zip(runs, logs)]}


def stage_summary(rows: list[dict[str, str]], threshold: float, window: int = ROLLING_WINDOW) -> list[dict]:
    """Per curriculum stage of a run's log: frames at its first and last logged update, how it
    was left, and the best and the last rolling success on it once the log's window is the
    stage's own (the promoting update itself is logged under the next stage, and after a resume
    its window may be short of `window` episodes).

    A row is logged after its update under the stage that follows it, so a stage's first row is
    the update that promoted it in, and the next stage's first row says whether the threshold did
    (else the stage budget). The log's window holds the last `window` episodes of any stage: for
    a while after a promotion it still holds the previous stage's episodes, those of the rollout
    collected during the promoting update and those the envs were in, up to one per env, while
    the new stage's long episodes end slowly. So a value counts once 2 x `window` episodes have
    ended after the stage's second row. A resumed trainer starts its window empty and its envs
    afresh (a resume shows as a drop in `time/elapsed_s`), and counting starts again there."""
    stages: list[dict] = []
    since: int | None = None
    prev_eps, last_elapsed = 0, 0.0
    for row in rows:
        env, eps, elapsed = row["charts/env"], int(row["charts/episodes"]), float(row["time/elapsed_s"])
        if not stages or stages[-1]["env"] != env:
            stages.append({"env": env, "first_frames": int(row["frames"]), "rows": 0, "best_success": None,
                           "final_success": None, "entry_success": float(row["charts/success_rate"])})
            since = 0 if len(stages) == 1 else None  # the first stage has no previous one to clear
        elif elapsed < last_elapsed:
            since = prev_eps
        stage = stages[-1]
        stage["rows"] += 1
        stage["last_frames"] = int(row["frames"])
        if since is None and stage["rows"] == 2:
            since = eps
        elif since is not None and eps - since >= 2 * window:
            success = float(row["charts/success_rate"])
            stage["best_success"] = max(stage["best_success"] or 0.0, success)
            stage["final_success"] = success
        last_elapsed, prev_eps = elapsed, eps
    for stage, following in zip(stages, [*stages[1:], None]):
        if following is None:
            stage["left_by"] = "end"
            continue
        stage["left_by"] = "threshold" if following["entry_success"] >= threshold else "stage budget"
    for stage in stages:
        del stage["rows"], stage["entry_success"]
    return stages


def _publish_logs(runs: list[TrainRun], dest: Path, name) -> list[str]:
    """Copy each run's log.csv to `dest/name(run)`; the copies' paths."""
    copies = []
    for run in runs:
        src = run.run_dir / "log.csv"
        if src.exists() and _log_rows(run.run_dir):
            target = dest / name(run)
            target.parent.mkdir(parents=True, exist_ok=True)
            with open(target, "w", newline="") as f:
                f.write(complete_text(src))
            copies.append(str(target))
    return copies


def _plot_curves(dest: Path, curves: dict[str, list[Path]], title: str, min_episodes: int) -> None:
    """return.png and success.png, from the rows logged once `min_episodes` episodes had ended;
    a run with no such row yet is left out (and a method with none of them)."""
    from lgrl_trainer.tools.plot import plot

    ready = {m: kept for m, paths in curves.items()
             if (kept := [p for p in paths if any(int(r["charts/episodes"]) >= min_episodes for r in read_rows(p))])}
    if not ready:
        return
    for metric, stem in (("charts/return", "return"), ("charts/success_rate", "success")):
        plot(sorted(ready.items(), key=lambda kv: _method_order(kv[0])), dest / f"{stem}.png", metric,
             smooth_window=5, title=title, min_episodes=min_episodes)


def _method_order(name: str) -> int:
    return METHODS.index(name) if name in METHODS else len(METHODS)


def _finish(name: str, failed: list[str], runs: list[TrainRun], results: Path, published_only: bool = False,
            evals: Sequence[EvalBatch] = ()) -> int:
    """Write status.json; 0 once every run and evaluation is done (or when only publishing), else 1."""
    _write_json(results / "status.json", {"experiment": name, "updated": time.strftime("%Y-%m-%dT%H:%M:%S"),
                                          "runs": [r.status() for r in runs], "failed": failed})
    if failed:
        log.error("%s: %d task(s) failed (%s); rerun the same command to resume them", name, len(failed), ", ".join(failed))
        return 1
    pending = [r.label for r in runs if not r.done]
    if pending:
        log.warning("%s: runs not finished: %s", name, ", ".join(pending))
        return 0 if published_only else 1
    unevaluated = [e.label for e in evals if not e.done]
    if unevaluated:
        log.warning("%s: evaluations not done: %s", name, ", ".join(unevaluated))
        return 0 if published_only else 1
    log.info("%s: all runs and evaluations done; outputs in %s", name, results)
    return 0


def _fmt(cell: tuple[float, float] | None) -> str:
    return "-" if cell is None else f"{cell[0]:.3f} / {cell[1]:.2f}"


def keycorridor_rows(results: Path, envs: Sequence[str] = tuple(TABLE2_ENVS), backends: Sequence[str] = BACKENDS) -> list[dict]:
    rows = []
    for method in METHODS:
        for short in envs:
            for backend in backends:
                data = _read_json(results / "eval" / f"{method}_{short}_{backend}.json")
                if data is None:
                    continue
                rows.append({"method": method, "env": short, "env_id": data["env"], "backend": backend,
                             "noisy_error_rate": data.get("noisy_error_rate") if backend == "noisy-rule" else None,
                             "success_rate": data["success_rate"], "avg_steps": data["avg_steps"],
                             "ci95": data.get("ci95"), "episodes": data["episodes"],
                             "frames_trained": data.get("frames_trained")})
    return rows


def write_keycorridor_table(results: Path, noisy_error_rate: float, budget: dict | None = None) -> dict:
    """table.json and table.md from the eval JSONs present (missing cells show as '-'); the episode
    count and the noisy error rate shown are the evaluations' own where there are any."""
    rows = keycorridor_rows(results)
    episodes = sorted({r["episodes"] for r in rows}) or [EPISODES]
    rates = sorted({r["noisy_error_rate"] for r in rows if r["noisy_error_rate"] is not None})
    if len(rates) > 1:
        raise ExperimentError(f"{results / 'eval'} mixes noisy-rule error rates {rates}: remove the stale JSONs")
    noisy_error_rate = rates[0] if rates else noisy_error_rate
    ours = {(r["method"], r["env"], r["backend"]): (r["success_rate"], r["avg_steps"]) for r in rows}
    targets = []
    for short, paper in PAPER_TABLE2.items():
        p_succ, p_steps = paper["lgrl"]
        o = ours.get(("lgrl", short, "rule"))
        targets.append({"env": short, "paper_success": p_succ, "paper_avg_steps": p_steps,
                        "ours_success": o[0] if o else None, "ours_avg_steps": o[1] if o else None,
                        "success_gap": round(o[0] - p_succ, 4) if o else None,
                        "steps_gap": round(o[1] - p_steps, 2) if o else None,
                        "beats_paper": (o[0] >= p_succ and o[1] <= p_steps) if o else None})
    retention = keycorridor_rows(results, tuple(RETENTION_ENVS), ("rule",))
    table = {"paper": {env: {m: {"success_rate": v[0], "avg_steps": v[1]} for m, v in d.items()} for env, d in PAPER_TABLE2.items()},
             "ours": rows, "lgrl_vs_paper": targets, "retention": retention, "noisy_error_rate": noisy_error_rate,
             "episodes": episodes}
    if budget is not None:
        table["budget"] = budget
    elif (old := _read_json(results / "table.json")) is not None and "budget" in old:
        table["budget"] = old["budget"]
    _write_json(results / "table.json", table)
    md = _keycorridor_markdown(ours, targets, episodes, noisy_error_rate, table.get("budget"))
    (results / "table.md").write_text(md + _retention_markdown(retention))
    return table


def _stages_markdown(runs: list[dict]) -> list[str]:
    staged = [r for r in runs if r.get("stages")]
    if not staged:
        return []
    lines = ["", "Stage by stage (from each run's log; rolling success over the last 200 episodes, counted once the",
             "window holds only the stage's own episodes, `-` before that: see experiments.stage_summary):", "",
             "| run | stage | frames | left by | best rolling success | last rolling success |", "|---|---|---|---|---|---|"]
    for r in staged:
        for st in r["stages"]:
            best = "-" if st["best_success"] is None else f"{st['best_success']:.3f}"
            final = "-" if st["final_success"] is None else f"{st['final_success']:.3f}"
            left = st["left_by"] if st["left_by"] != "end" else ("end" if r["done"] else "training")
            lines.append(f"| {r['run']} | {st['env']} | {st['first_frames']:,}-{st['last_frames']:,} | {left} | {best} | {final} |")
    return lines


def _retention_markdown(rows: list[dict]) -> str:
    if not rows:
        return ""
    cells = {(r["method"], r["env"]): (r["success_rate"], r["avg_steps"]) for r in rows}
    episodes = " or ".join(map(str, sorted({r["episodes"] for r in rows})))
    lines = ["", (f"The curriculum's first stages, evaluated again after the whole curriculum ({episodes} episodes, "
                  "rule subgoals): what the agent kept of them."), "",
             "| method | " + " | ".join(f"{short} ({env})" for short, env in RETENTION_ENVS.items()) + " |",
             "|---|" + "---|" * len(RETENTION_ENVS)]
    for method in METHODS:
        if any((method, short) in cells for short in RETENTION_ENVS):
            lines.append(f"| {method} | " + " | ".join(_fmt(cells.get((method, short))) for short in RETENTION_ENVS) + " |")
    return "\n".join(lines) + "\n"


def _keycorridor_markdown(ours: dict, targets: list[dict], episodes: list[int], rate: float, budget: dict | None) -> str:
    head = ["method"]
    for short in TABLE2_ENVS:
        head += [f"{short} paper", f"{short} ours (rule)", f"{short} ours (noisy-rule {rate:g})"]
    lines = [
        "# KeyCorridor experiment (paper 4.4) next to the paper's Table 2",
        "",
        f"Success rate / average steps; ours over {' or '.join(map(str, episodes))} episodes (seeds from 0), actions sampled from",
        "the policy, subgoals from the planner service (`rule`, and `noisy-rule`, a simulated imperfect LLM, at",
        f"error rate {rate:g}). Paper: Yang, Liu, Li 2025, Table 2 (1000 episodes). `-`: not evaluated yet.",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for method in METHODS:
        cells = [method]
        for short in TABLE2_ENVS:
            cells += [_fmt(PAPER_TABLE2[short][method]), _fmt(ours.get((method, short, "rule"))),
                      _fmt(ours.get((method, short, "noisy-rule")))]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "lgrl against the paper's lgrl (rule subgoals; gap = ours - paper):", "",
              "| env | paper | ours | success gap | steps gap | beats paper |", "|---|---|---|---|---|---|"]
    for t in targets:
        o = (t["ours_success"], t["ours_avg_steps"]) if t["ours_success"] is not None else None
        gap = "-" if o is None else f"{t['success_gap']:+.3f}"
        steps = "-" if o is None else f"{t['steps_gap']:+.2f}"
        beats = "-" if o is None else ("yes" if t["beats_paper"] else "no")
        lines.append(f"| {t['env']} | {_fmt((t['paper_success'], t['paper_avg_steps']))} | {_fmt(o)} | {gap} | {steps} | {beats} |")
    if budget:
        lines += ["", f"Training budget: {budget['frames_per_run']:,} frames per method (curriculum "
                  f"{' -> '.join(KEYCORRIDOR_CURRICULUM)}, a stage promoted at the threshold or after "
                  f"{budget.get('stage_frames', KEYCORRIDOR_STAGE_FRAMES):,} frames on it; a run ends early when S3R3 "
                  "reaches the threshold).", ""]
        lines += ["| run | frames trained | last stage | rolling success | wall s | done |", "|---|---|---|---|---|---|"]
        for r in budget["runs"]:
            lines.append(f"| {r['run']} | {r['frames_trained']:,} | {r['last_env']} | {r['rolling_success_rate']:.3f} | "
                         f"{r['wall_s']:.0f} | {'yes' if r['done'] else 'no'} |")
        lines += _stages_markdown(budget["runs"])
    return "\n".join(lines) + "\n"


# --- transfer: keycorridor under the tuned protocol (lgrl_trainer.tools.transfer) ---------------------


def transfer_runs(s: Settings) -> list[TrainRun]:
    from lgrl_trainer.tools import transfer

    transfer.check_zero_shot()
    agents_dir = s.results / "agents" / transfer.EXPERIMENT
    return [
        TrainRun(f"{transfer.EXPERIMENT}/{a.name}", agents_dir / a.name,
                 ["--curriculum", ",".join(transfer.STAGES), "--curriculum-threshold", str(s.curriculum_threshold),
                  "--method", a.method, "--seed", str(a.seed), "--threads", "1", *transfer.TRAIN_ARGS,
                  *(SMALL_TRAIN_ARGS if s.small else [])], s.frames)
        for a in transfer.agents(s.methods)
    ]


def transfer_evals(s: Settings, run: TrainRun) -> list[EvalBatch]:
    from lgrl_trainer.tools import transfer

    out = s.results / "keycorridor" / "tuned" / "eval"
    name = run.run_dir.name
    extra = {"method": name.rsplit("-s", 1)[0], "experiment": transfer.EXPERIMENT, "protocol": transfer.PROTOCOL}
    batch = s.eval_batch or transfer.EVAL_BATCH
    batches = []
    for backend in BACKENDS:
        envs = {str(out / f"{name}_{short}_{backend}.json"): env for short, env in TABLE2_ENVS.items()}
        noisy = {"noisy_error_rate": s.noisy_error_rate} if backend == "noisy-rule" else {}
        batches.append(EvalBatch(f"eval/{name}/{backend}", run.run_dir, envs, backend, s.episodes, extra | noisy,
                                 after=run, batch=batch))
    kept = {str(out / f"{name}_{short}_rule.json"): env for short, env in RETENTION_ENVS.items()}
    batches.append(EvalBatch(f"eval/{name}/retention", run.run_dir, kept, "rule", s.episodes, extra | {"retention": True},
                             after=run, batch=batch))
    return batches


def run_transfer(s: Settings, check: bool = False) -> int:
    from lgrl_trainer.tools import transfer

    runs = transfer_runs(s)
    results = s.results / "keycorridor" / "tuned"
    if check:
        with planner_for(s, s.runs / "transfer" / "planner-data", s.noisy_error_rate) as url:
            problems = transfer.check_published(results / "eval", _trainer_cmd(), url)
        for p in problems:
            log.error("%s", p)
        log.info("re-evaluated the published agents: %s", "every figure re-made" if not problems else f"{len(problems)} differences")
        return 1 if problems else 0
    tasks = [t for run in runs for t in (run, *transfer_evals(s, run))]
    failed: list[str] = []
    if not s.publish_only:
        needed = any(not t.done for t in tasks)
        with planner_for(s, s.runs / "transfer" / "planner-data", s.noisy_error_rate, needed) as url:
            failed = s.tasks_runner().run(tasks, url)
    if s.dry_run:
        return 0
    for run in runs:
        if run.done and transfer.slim_checkpoint(run.run_dir):
            log.info("%s: published without its optimizer state", run.run_dir)
    logs = {r.run_dir.name: r.run_dir / "log.csv" for r in runs if (r.run_dir / "log.csv").exists()}
    curves: dict[str, list[Path]] = {}
    for name, path in logs.items():
        curves.setdefault(name.rsplit("-s", 1)[0], []).append(path)
    if curves:
        _plot_curves(results, curves, f"KeyCorridor curriculum, {transfer.PROTOCOL}", s.plot_min_episodes)
    paper_rows = keycorridor_rows(s.results / "keycorridor") + keycorridor_rows(s.results / "keycorridor", tuple(RETENTION_ENVS), ("rule",))
    table = transfer.tuned_table(results / "eval", paper_rows) | {"runs": [r.status() for r in runs]}
    _write_json(results / "table.json", table)
    (results / "table.md").write_text(transfer.tuned_markdown(table, PAPER_TABLE2))
    return _finish(transfer.EXPERIMENT, failed, runs, results, s.publish_only, evals=[t for t in tasks if isinstance(t, EvalBatch)])


# --- convergence (paper 4.5) --------------------------------------------------------------------


def convergence_runs(s: Settings) -> list[TrainRun]:
    return [
        TrainRun(f"convergence/{task}/{m}/seed{seed}", s.runs / "convergence" / task / m / f"seed{seed}",
                 [*CONVERGENCE_TASKS[task], "--method", m, "--seed", str(seed), *s.train_extra], s.frames)
        for task in s.tasks for m in s.methods for seed in s.seeds
    ]


# The mixed task's envs, each evaluated on its own once a run is trained: the log's rolling
# success is over the episodes of both, most of them GoToObject's (3 envs in 4, shorter episodes).
MIXED_EVAL_ENVS: dict[str, str] = {"UnlockPickup": resolve_env_id("UnlockPickup"), "GoToObject": resolve_env_id("GoToObject")}
# They are new with the fifth session, so they use the batched evaluator from the start (its
# figures do not depend on the batch; the Table 2 ones were made one episode at a time).
MIXED_EVAL_BATCH = 32


def convergence_evals(s: Settings, runs: list[TrainRun]) -> list[EvalBatch]:
    """For each run of the mixed task: rule subgoals, `s.episodes` episodes on each of its envs."""
    batches = []
    for run in runs:
        task, method, seed = run.run_dir.parent.parent.name, run.run_dir.parent.name, run.run_dir.name
        if task != "mixed":
            continue
        out = s.results / "convergence" / task / "eval"
        envs = {str(out / f"{method}_{seed}_{short}.json"): env for short, env in MIXED_EVAL_ENVS.items()}
        batch = s.eval_batch or MIXED_EVAL_BATCH
        batches.append(EvalBatch(f"eval/{task}/{method}/{seed}", run.run_dir, envs, "rule", s.episodes,
                                 {"method": method, "experiment": "convergence", "task": task, "train_seed": seed},
                                 after=run, batch=batch))
    return batches


def run_convergence(s: Settings) -> int:
    runs = convergence_runs(s)
    tasks = [t for run in runs for t in (run, *convergence_evals(s, [run]))]
    needed = any(not t.done for t in tasks)
    failed: list[str] = []
    if not s.publish_only:
        with planner_for(s, s.runs / "convergence" / "planner-data", s.noisy_error_rate, needed) as url:
            failed = s.tasks_runner().run(tasks, url)
    if s.dry_run:
        return 0
    results = s.results / "convergence"
    for task in s.tasks:
        mine = [r for r in runs if r.label.startswith(f"convergence/{task}/")]
        copies = _publish_logs(mine, results / task, lambda r: f"{r.run_dir.parent.name}_{r.run_dir.name}.csv")
        by_method: dict[str, list[Path]] = {}
        for c in copies:
            by_method.setdefault(Path(c).stem.rsplit("_seed", 1)[0], []).append(Path(c))
        if by_method:
            title = "UnlockPickup" if task == "unlockpickup" else "UnlockPickup : GoToObject = 1 : 3"
            _plot_curves(results / task, by_method, title, s.plot_min_episodes)
        summary = _convergence_summary(mine, s)
        _write_json(results / task / "summary.json", summary)
        (results / task / "summary.md").write_text(_convergence_markdown(task, summary))
    return _finish("convergence", failed, runs, results, s.publish_only, evals=[t for t in tasks if isinstance(t, EvalBatch)])


# Rolling success levels whose first crossing the convergence summary reports.
CONVERGENCE_LEVELS = (0.5, 0.9)
CURVE_POINTS = (500_000, 1_000_000, 1_500_000, 2_000_000)
"""Frames at which the summary reads each run's rolling success off its curve."""


def frames_to_success(rows: list[dict[str, str]], level: float, window: int = ROLLING_WINDOW) -> int | None:
    """Frames at the first logged update whose rolling success reaches `level`, counted once
    `window` episodes have ended; None if the run never reaches it."""
    for row in rows:
        if int(row["charts/episodes"]) >= window and float(row["charts/success_rate"]) >= level:
            return int(row["frames"])
    return None


def success_at(rows: list[dict[str, str]], frames: int) -> float | None:
    """Rolling success of the last logged update at or before `frames`; None if the run has not
    got there."""
    if not rows or int(rows[-1]["frames"]) < frames:
        return None
    before = [r for r in rows if int(r["frames"]) <= frames]
    return float(before[-1]["charts/success_rate"]) if before else None


def _run_evals(s: Settings, run: TrainRun) -> dict:
    """The run's own evaluations (mixed task): env short name -> success, steps, episodes."""
    found = {}
    for batch in convergence_evals(s, [run]):
        for out, env in batch.envs.items():
            if (data := _read_json(Path(out))) is not None:
                short = next(k for k, v in MIXED_EVAL_ENVS.items() if v == env)
                found[short] = {"success_rate": data["success_rate"], "avg_steps": data["avg_steps"],
                                "episodes": data["episodes"], "frames_trained": data.get("frames_trained")}
    return found


def _convergence_summary(runs: list[TrainRun], s: Settings) -> dict:
    by_method: dict[str, list[dict]] = {}
    for r in runs:
        rows = _log_rows(r.run_dir)
        reached = {f"frames_to_{lv:g}": frames_to_success(rows, lv) for lv in CONVERGENCE_LEVELS}
        best = max((float(x["charts/success_rate"]) for x in rows if int(x["charts/episodes"]) >= ROLLING_WINDOW), default=None)
        evals = {"eval": e} if (e := _run_evals(s, r)) else {}
        curve = {"rolling_success_at": {str(f): success_at(rows, f) for f in CURVE_POINTS}}
        by_method.setdefault(r.run_dir.parent.name, []).append(
            r.status(rows) | {"best_rolling_success_rate": best} | reached | curve | evals)
    methods = {}
    for m, st in by_method.items():
        finals = [x["rolling_success_rate"] for x in st if x["frames_trained"]]
        methods[m] = {"seeds": len(st), "mean_final_rolling_success": sum(finals) / len(finals) if finals else None}
        for lv in CONVERGENCE_LEVELS:
            hits = [x[f"frames_to_{lv:g}"] for x in st if x[f"frames_to_{lv:g}"] is not None]
            methods[m][f"seeds_reaching_{lv:g}"] = len(hits)
            methods[m][f"mean_frames_to_{lv:g}"] = round(sum(hits) / len(hits)) if hits else None
        if evals := mean_evals(st):
            methods[m]["mean_eval"] = evals
        methods[m]["runs"] = st
    wall = sum(x["wall_s"] or 0.0 for st in by_method.values() for x in st)
    return {"frames_per_run": s.frames, "seeds": s.seeds, "rolling_window": ROLLING_WINDOW,
            "wall_s_all_runs": round(wall, 1), "methods": methods}


def mean_evals(runs: list[dict]) -> dict[str, dict]:
    """Per env, the mean success and steps over the runs evaluated on it (mixed task); the
    seeds' spread stays in the per-run rows."""
    out = {}
    for short in MIXED_EVAL_ENVS:
        cells = [r["eval"][short] for r in runs if short in r.get("eval", {})]
        if cells:
            out[short] = {"seeds": len(cells),
                          "success_rate": sum(c["success_rate"] for c in cells) / len(cells),
                          "avg_steps": sum(c["avg_steps"] for c in cells) / len(cells)}
    return out


def _cell(run: dict, short: str) -> tuple[float, float] | None:
    e = run.get("eval", {}).get(short)
    return (e["success_rate"], e["avg_steps"]) if e else None


def _mean_cell(e: dict | None) -> str:
    return "-" if e is None else f"{_fmt((e['success_rate'], e['avg_steps']))} ({e['seeds']})"


def _convergence_markdown(task: str, summary: dict) -> str:
    levels = " / ".join(f"{lv:g}" for lv in CONVERGENCE_LEVELS)
    evals = task == "mixed"
    eval_head = "".join(f" {short} eval |" for short in MIXED_EVAL_ENVS) if evals else ""
    lines = [f"# Convergence, `{task}`: {summary['frames_per_run']:,} frames per run", "",
             f"Rolling success over the last {summary['rolling_window']} episodes (counted once that many have ended).",
             "Frames to a level: the first logged update at or above it; `never` within the budget; unfinished runs",
             "are marked."]
    if evals:
        lines.append("Eval: the trained agent on each env alone, success / average steps (eval/*.json; rule subgoals).")
    lines += ["", f"| method | seed | frames trained | final | best | frames to {levels} |{eval_head}",
              "|---|---|---|---|---|---|" + "---|" * (len(MIXED_EVAL_ENVS) if evals else 0)]
    for m in sorted(summary["methods"], key=_method_order):
        for r in summary["methods"][m]["runs"]:
            to = " / ".join(f"{r[f'frames_to_{lv:g}']:,}" if r[f"frames_to_{lv:g}"] is not None else "never"
                            for lv in CONVERGENCE_LEVELS)
            best = "-" if r["best_rolling_success_rate"] is None else f"{r['best_rolling_success_rate']:.3f}"
            done = "" if r["done"] else (" (training)" if r["frames_trained"] else " (not started)")
            cells = "".join(f" {_fmt(_cell(r, short))} |" for short in MIXED_EVAL_ENVS) if evals else ""
            lines.append(f"| {m} | {r['run'].rsplit('seed', 1)[1]} | {r['frames_trained']:,}{done} | "
                         f"{r['rolling_success_rate']:.3f} | {best} | {to} |{cells}")
    mean_head = "".join(f" {short} eval, mean (seeds) |" for short in MIXED_EVAL_ENVS) if evals else ""
    lines += ["", f"| method | seeds | mean final | seeds reaching {levels} | mean frames to {levels} (of those) |{mean_head}",
              "|---|---|---|---|---|" + "---|" * (len(MIXED_EVAL_ENVS) if evals else 0)]
    for m in sorted(summary["methods"], key=_method_order):
        d = summary["methods"][m]
        final = "-" if d["mean_final_rolling_success"] is None else f"{d['mean_final_rolling_success']:.3f}"
        reach = " / ".join(str(d[f"seeds_reaching_{lv:g}"]) for lv in CONVERGENCE_LEVELS)
        means = " / ".join(f"{d[f'mean_frames_to_{lv:g}']:,}" if d[f"mean_frames_to_{lv:g}"] is not None else "-"
                           for lv in CONVERGENCE_LEVELS)
        cells = "".join(f" {_mean_cell(d.get('mean_eval', {}).get(short))} |" for short in MIXED_EVAL_ENVS) if evals else ""
        lines.append(f"| {m} | {d['seeds']} | {final} | {reach} | {means} |{cells}")
    points = " / ".join(f"{f / 1e6:g}M" for f in CURVE_POINTS)
    lines += ["", f"Rolling success at {points} frames, seeds in order:", "",
              "| method | " + " | ".join(f"{f / 1e6:g}M" for f in CURVE_POINTS) + " |",
              "|---|" + "---|" * len(CURVE_POINTS)]
    for m in sorted(summary["methods"], key=_method_order):
        runs = summary["methods"][m]["runs"]
        cols = [" / ".join("-" if (v := r["rolling_success_at"][str(f)]) is None else f"{v:.3f}" for r in runs)
                for f in CURVE_POINTS]
        lines.append(f"| {m} | " + " | ".join(cols) + " |")
    lines += ["", f"Wall time, all runs: {summary['wall_s_all_runs'] / 3600:.1f} h (each run's `wall_s`, summed)."]
    return "\n".join(lines) + "\n"


# --- robustness ---------------------------------------------------------------------------------


ROBUSTNESS_ENV = "KeyCorridorS3R3"


def run_robustness(s: Settings, method: str = "lgrl", checkpoint: Path | None = None, env: str = ROBUSTNESS_ENV) -> int:
    """The agent of `checkpoint` (default: the keycorridor run of `method`) on `env` (a short
    name of TABLE2_ENVS or any alias), subgoals from noisy-rule at each error rate."""
    if checkpoint is None:
        checkpoint = s.runs / "keycorridor" / method
        if not (checkpoint / DONE_FILE).exists() and not s.dry_run:
            raise ExperimentError(f"{checkpoint} has no finished run: run the keycorridor experiment first "
                                  f"(python -m lgrl_trainer.experiments keycorridor{' --small' if s.small else ''})")
    elif not (checkpoint / "checkpoint.pt").exists():
        raise ExperimentError(f"--checkpoint {checkpoint} holds no checkpoint.pt")
    env_id = TABLE2_ENVS.get(env) or resolve_env_id(env)
    results = s.results / "robustness"
    failed: list[str] = []
    for rate in s.error_rates:
        out = results / "eval" / f"{method}_{env}_noisy-rule-{rate:g}.json"
        batch = EvalBatch(f"robustness/{env}/{rate:g}", checkpoint, {str(out): env_id}, "noisy-rule", s.episodes,
                          {"method": method, "experiment": "robustness", "noisy_error_rate": rate,
                           "checkpoint_dir": str(checkpoint)}, batch=s.eval_batch or 1)
        if batch.done:
            log.info("%s: done, skipped", batch.label)
            continue
        # The error rate is a planner setting: one planner per rate (answers are cached per rate).
        with planner_for(s, s.runs / "robustness" / f"planner-{rate:g}", rate) as url:
            failed += s.tasks_runner(jobs=1).run([batch], url)
    if s.dry_run:
        return 0
    write_robustness_table(results, method, s.error_rates, env)
    return 1 if failed else 0


def write_robustness_table(results: Path, method: str, rates: list[float], env: str = ROBUSTNESS_ENV) -> dict:
    rows = []
    for rate in rates:
        data = _read_json(results / "eval" / f"{method}_{env}_noisy-rule-{rate:g}.json")
        if data is not None:
            rows.append({"error_rate": rate, "success_rate": data["success_rate"], "avg_steps": data["avg_steps"],
                         "ci95": data.get("ci95"), "episodes": data["episodes"], "frames_trained": data.get("frames_trained")})
    env_id = TABLE2_ENVS.get(env) or resolve_env_id(env)
    table = {"method": method, "env": env_id, "backend": "noisy-rule", "rows": rows}
    name = "table" if env == ROBUSTNESS_ENV else f"table_{env}"
    _write_json(results / f"{name}.json", table)
    lines = [f"# Robustness: `{method}` on {env} with subgoals from `noisy-rule`", "",
             "noisy-rule is the rule planner with seeded LLM-like errors (wrong colour, wrong object, skipped step,",
             "unparseable answer) at the given rate: a simulation of an imperfect LLM, not a model.", "",
             "| error rate | success | 95% CI | avg steps | episodes |", "|---|---|---|---|---|"]
    for r in rows:
        ci = f"[{r['ci95'][0]:.3f}, {r['ci95'][1]:.3f}]" if r["ci95"] else "-"
        lines.append(f"| {r['error_rate']:g} | {r['success_rate']:.3f} | {ci} | {r['avg_steps']:.2f} | {r['episodes']} |")
    (results / f"{name}.md").write_text("\n".join(lines) + "\n")
    return table


# --- command line -------------------------------------------------------------------------------


def _ints(value: str) -> list[int]:
    return [int(v) for v in value.split(",") if v.strip()]


def _floats(value: str) -> list[float]:
    return [float(v) for v in value.split(",") if v.strip()]


def _names(value: str) -> list[str]:
    return [v.strip() for v in value.split(",") if v.strip()]


def _common(p: argparse.ArgumentParser, frames: int | None) -> None:
    if frames is not None:
        p.add_argument("--frames", "--budget", dest="frames", type=int, default=None,
                       help=f"frame budget per training run (default {frames:,}; --small: {SMALL_FRAMES})")
    else:
        p.set_defaults(frames=None)
    p.add_argument("--episodes", type=int, default=None, help=f"evaluation episodes (default {EPISODES}; --small: {SMALL_EPISODES})")
    p.add_argument("--methods", type=_names, default=None, help=f"comma-separated (default all: {','.join(METHODS)})")
    p.add_argument("--seeds", type=_ints, default=None, help="training seeds (convergence; default 1,2,3; --small: 1,2)")
    p.add_argument("--tasks", type=_names, default=None, help=f"convergence tasks (default {','.join(CONVERGENCE_TASKS)})")
    p.add_argument("--jobs", type=int, default=None,
                   help="tasks at a time (default: 2 on local Ray, one per core here; on a cluster, as its CPUs allow)")
    p.add_argument("--ray-address", default=None, metavar="ADDRESS",
                   help="run the trainings and evaluations on this Ray cluster (HOST:PORT or ray://...); default: local Ray")
    p.add_argument("--task-cpus", type=float, default=1.0, help="CPUs each training run or evaluation declares to Ray (default 1)")
    p.add_argument("--planner-url", default=None,
                   help="keycorridor, convergence: use this planner (or comma-separated replicas) instead of starting one "
                        "on loopback; needed when tasks run on other hosts")
    p.add_argument("--curriculum-threshold", type=float, default=KEYCORRIDOR_THRESHOLD,
                   help=f"keycorridor: rolling success that promotes a stage and ends the run (default {KEYCORRIDOR_THRESHOLD})")
    p.add_argument("--curriculum-stage-frames", type=int, default=None,
                   help=f"keycorridor: frames after which a stage is promoted below the threshold "
                        f"(default {KEYCORRIDOR_STAGE_FRAMES:,}; --small: 0, none)")
    p.add_argument("--noisy-error-rate", type=float, default=NOISY_ERROR_RATE,
                   help=f"keycorridor: error rate of the noisy-rule evaluation row (default {NOISY_ERROR_RATE})")
    p.add_argument("--error-rates", type=_floats, default=None,
                   help=f"robustness: noisy-rule error rates (default {','.join(f'{r:g}' for r in ROBUSTNESS_RATES)})")
    p.add_argument("--eval-batch", type=int, default=None, metavar="N",
                   help="episodes in lockstep per evaluation (eval --batch: much faster, other draws, same statistics); "
                        f"default 1 for keycorridor and robustness, as their committed results, {MIXED_EVAL_BATCH} for "
                        "mixed convergence. An existing evaluation JSON is kept: delete it to redo it")
    p.add_argument("--results-dir", type=Path, default=None, help="default results/ (--small: runs/small/results)")
    p.add_argument("--runs-dir", type=Path, default=None, help="default runs/ (--small: runs/small/runs)")
    p.add_argument("--small", action="store_true", help="tiny budgets to test the plumbing (never a result)")
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="robustness: the run dir to evaluate (default: the keycorridor lgrl run)")
    p.add_argument("--env", default=None, help=f"robustness: the env, a short name (default {ROBUSTNESS_ENV})")
    p.add_argument("--dry-run", action="store_true", help="print the commands that would run, run nothing")
    p.add_argument("--publish-only", action="store_true",
                   help="keycorridor, convergence: write results/ (logs, plots, tables, status) from the runs as they "
                        "stand, finished or not; train and evaluate nothing (safe while the experiment runs)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="experiment", required=True, metavar="EXPERIMENT")
    for name, frames, text in (
        ("keycorridor", KEYCORRIDOR_FRAMES, "paper 4.4: curriculum to KeyCorridorS3R3, four methods, Table 2 evaluations"),
        ("convergence", CONVERGENCE_FRAMES, "paper 4.5: UnlockPickup alone and mixed 1:3 with GoToObject, learning curves"),
        ("transfer", KEYCORRIDOR_FRAMES, "keycorridor under the tuned protocol (lgrl_trainer.tools.transfer): published agents"),
        ("robustness", None, "the keycorridor lgrl agent with noisy-rule subgoals at several error rates"),
        ("table", None, "re-render results/keycorridor/table.md and table.json from the eval JSONs"),
    ):
        _common(sub.add_parser(name, help=text, description=text), frames)
    sub.choices["transfer"].add_argument("--check", action="store_true",
                                         help="re-evaluate the published agents and compare with the committed JSONs")


def run(args: argparse.Namespace) -> int:
    default_frames = {"keycorridor": KEYCORRIDOR_FRAMES, "transfer": KEYCORRIDOR_FRAMES,
                      "convergence": CONVERGENCE_FRAMES}.get(args.experiment, 0)
    try:
        if args.experiment != "robustness" and (args.checkpoint or args.env):
            raise ExperimentError("--checkpoint and --env are options of robustness")
        if args.planner_url and args.experiment not in ("keycorridor", "convergence", "transfer"):
            raise ExperimentError("--planner-url is an option of keycorridor, convergence and transfer (robustness starts a planner per error rate)")
        if args.publish_only and args.experiment not in ("keycorridor", "convergence", "transfer"):
            raise ExperimentError("--publish-only is an option of keycorridor, convergence and transfer")
        s = settings_from_args(args, default_frames)
        if args.experiment == "keycorridor":
            return run_keycorridor(s)
        if args.experiment == "convergence":
            return run_convergence(s)
        if args.experiment == "transfer":
            return run_transfer(s, check=args.check)
        if args.experiment == "robustness":
            return run_robustness(s, checkpoint=args.checkpoint, env=args.env or ROBUSTNESS_ENV)
        write_keycorridor_table(s.results / "keycorridor", s.noisy_error_rate)
        print((s.results / "keycorridor" / "table.md").read_text())
        return 0
    except ExperimentError as exc:
        print(f"experiments {args.experiment}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m lgrl_trainer.experiments", description=__doc__.splitlines()[0])
    parser.add_argument("--log-level", default="INFO")
    add_arguments(parser)
    args = parser.parse_args(argv)
    from lgrl_trainer.logging_setup import configure_logging

    configure_logging(args.log_level)
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
