"""What every experiment publishes at its end: the runs' logs and curves, and status.json."""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from pathlib import Path

from lgrl_trainer.rl.config import METHODS
from lgrl_trainer.runs.run_log import complete_text, read_rows
from lgrl_trainer.tools.experiments.tasks import EvalBatch, TrainRun, _log_rows
from lgrl_trainer.tools.json_files import write_json

log = logging.getLogger(__name__)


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
    write_json(results / "status.json", {"experiment": name, "updated": time.strftime("%Y-%m-%dT%H:%M:%S"),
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
