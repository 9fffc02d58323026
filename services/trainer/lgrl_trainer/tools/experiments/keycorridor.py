"""`experiments keycorridor` (paper 4.4): the curriculum to KeyCorridorS3R3 for each method, its
Table 2 evaluations, and the table next to the paper's (also `experiments table`)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from lgrl_trainer.rl.config import METHODS
from lgrl_trainer.tools.experiments.publish import _finish, _fmt, _plot_curves, _publish_logs
from lgrl_trainer.tools.experiments.settings import (
    BACKENDS,
    EPISODES,
    KEYCORRIDOR_CURRICULUM,
    KEYCORRIDOR_SEED,
    KEYCORRIDOR_STAGE_FRAMES,
    PAPER_TABLE2,
    RETENTION_ENVS,
    ROLLING_WINDOW,
    TABLE2_ENVS,
    ExperimentError,
    Settings,
)
from lgrl_trainer.tools.experiments.tasks import EvalBatch, TrainRun, _log_rows, _read_json, planner_for
from lgrl_trainer.tools.json_files import write_json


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
    write_json(results / "table.json", table)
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
