"""`experiments convergence` (paper 4.5): UnlockPickup alone and mixed 1:3 with GoToObject, every
method over several seeds; learning curves, frames to a success level, and the mixed task's evaluations."""

from __future__ import annotations

from pathlib import Path

from lgrl_trainer.rl.config import resolve_env_id
from lgrl_trainer.tools.experiments.publish import _finish, _fmt, _method_order, _plot_curves, _publish_logs
from lgrl_trainer.tools.experiments.settings import CONVERGENCE_TASKS, ROLLING_WINDOW, Settings
from lgrl_trainer.tools.experiments.tasks import EvalBatch, TrainRun, _log_rows, _read_json, planner_for
from lgrl_trainer.tools.json_files import write_json


def convergence_runs(s: Settings) -> list[TrainRun]:
    return [
        TrainRun(f"convergence/{task}/{m}/seed{seed}", s.runs / "convergence" / task / m / f"seed{seed}",
                 [*CONVERGENCE_TASKS[task], "--method", m, "--seed", str(seed), *s.train_extra], s.frames)
        for task in s.tasks for m in s.methods for seed in s.seeds
    ]


# The mixed task's envs, each evaluated on its own once a run is trained: the log's rolling
# success is over the episodes of both, most of them GoToObject's (3 envs in 4, shorter episodes).
MIXED_EVAL_ENVS: dict[str, str] = {"UnlockPickup": resolve_env_id("UnlockPickup"), "GoToObject": resolve_env_id("GoToObject")}
# They came after the Table 2 evaluations, so they use the batched evaluator from the start (its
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
        write_json(results / task / "summary.json", summary)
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
