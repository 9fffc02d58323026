"""What an experiment runs: its planner, its training runs (TrainRun) and evaluations (EvalBatch),
each deciding from its files whether it is done."""

from __future__ import annotations

import json
import logging
import sys
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path

from lgrl_trainer.planning.planner_process import PlannerProcess, PlannerStartError, console_script
from lgrl_trainer.runs.run_log import read_rows, training_seconds
from lgrl_trainer.tools.experiments.settings import DONE_FILE, ExperimentError, Settings
from lgrl_trainer.tools.json_files import write_json

log = logging.getLogger(__name__)


# --- the planner --------------------------------------------------------------------------------


def _console_script(name: str) -> str:
    try:
        return console_script(name)
    except FileNotFoundError as exc:
        raise ExperimentError(str(exc)) from exc


@contextmanager
def planner_server(data_dir: Path, noisy_error_rate: float, ready_timeout_s: float = 90.0,
                   env: dict[str, str] | None = None) -> Iterator[str]:
    """`lgrl-planner serve` (rule backend; noisy-rule at `noisy_error_rate` for requests that name
    it; `env`: further settings) on a free loopback port; yields its URL and stops it on exit."""
    planner = PlannerProcess(
        data_dir, env={"LGRL_PLANNER_NOISY_ERROR_RATE": repr(float(noisy_error_rate)), **(env or {})},
        ready_timeout_s=ready_timeout_s,
    )
    try:
        planner.start()
    except PlannerStartError as exc:
        raise ExperimentError(str(exc)) from exc
    try:
        log.info("planner at %s (noisy-rule error rate %g, data %s%s)", planner.url, noisy_error_rate, data_dir,
                 "".join(f", {k}={v}" for k, v in (env or {}).items()))
        yield planner.url
    finally:
        planner.stop()


def planner_for(s: "Settings", data_dir: Path, noisy_error_rate: float, needed: bool = True,
                env: dict[str, str] | None = None):
    """The experiment's planner (`env`: its settings beyond the noisy-rule rate); none when
    nothing is left to run, nor for a dry run (which prints its commands with a placeholder URL).
    A --planner-url service is the user's: its settings must be `env`'s."""
    if s.dry_run or not needed:
        return nullcontext(s.planner_url or "http://127.0.0.1:PORT")
    if s.planner_url:
        if env:
            log.warning("--planner-url %s: it must run with %s", s.planner_url, " ".join(f"{k}={v}" for k, v in env.items()))
        return nullcontext(s.planner_url)
    return planner_server(data_dir, noisy_error_rate, env=env)


# --- tasks: training runs and evaluations -------------------------------------------------------


def _trainer_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "lgrl_trainer.cli", "--log-level", "WARNING", *args]


def _read_json(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.exists() else None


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
        write_json(self.run_dir / "driver.json", info)
        if returncode == 0:
            rows = _log_rows(self.run_dir)
            row = rows[-1] if rows else {}
            write_json(self.run_dir / DONE_FILE, {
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
            # The row records its --batch itself (lgrl_trainer.tools.evaluate.to_json).
            write_json(Path(out), {**by_env[env], **self.extra, "checkpoint": str(self.checkpoint),
                                   "frames_trained": trained.get("frames_trained")})
        self._tmp.unlink()
