"""`lgrl-trainer coverage`: the rule planner + scripted executor on every MiniGrid-/BabyAI- env.

    lgrl-trainer coverage [--episodes 100] [--full-episodes 20] [--seed 10000] [--jobs 2]
        [--out results/coverage] [--env ID,...]

Each registered env is first checked as `train` and `eval` check it (lgrl_trainer.grounding.missions): an env
whose missions the planner cannot read, or that cannot be built here, is listed as refused with
its reason. The others are evaluated (lgrl_trainer.tools.evaluate.evaluate_env) under partial and full
view. Seeds start at 10,000, away from the seeds the planner was developed on (0-99).

Resumable: each (env, view) result is its own JSON under OUT/envs/, and a rerun skips those that
exist; `--jobs` evaluates that many at once in worker processes. At the end OUT/coverage.json
(every result, the refused envs, the totals) and OUT/coverage.md (the table) are written.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import logging
import multiprocessing
import sys
import time
from dataclasses import asdict
from pathlib import Path

import gymnasium as gym
import minigrid  # noqa: F401  (registers the MiniGrid and BabyAI envs)

log = logging.getLogger(__name__)

TARGET = 0.95
"""The success rate (partial view) an env must reach to count as covered."""


def registry_envs() -> list[str]:
    return sorted(e for e in gym.registry if e.startswith(("MiniGrid-", "BabyAI-")))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--episodes", type=int, default=100, help="episodes per env under partial view (default 100)")
    p.add_argument("--full-episodes", type=int, default=20, help="episodes per env under full view (default 20; 0: none)")
    p.add_argument("--seed", type=int, default=10_000, help="first seed (default 10000, untuned)")
    p.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    p.add_argument("--out", type=Path, default=Path("results/coverage"), help="output folder")
    p.add_argument("--env", default=None, help="only these env ids, comma-separated (default: the whole registry)")


def refusal(env_id: str) -> str | None:
    """Why `env_id` cannot be planned for (its reason line), or None."""
    from lgrl_trainer.grounding.missions import MissionRefused, check_missions

    try:
        with contextlib.redirect_stdout(io.StringIO()):  # BabyAI prints its rejection sampling
            check_missions([env_id])
    except MissionRefused as exc:
        return str(exc).removeprefix(f"{env_id}: ")
    except Exception as exc:  # noqa: BLE001  (an env that cannot be built here: say why, go on)
        return f"cannot be built here: {type(exc).__name__}: {exc}"
    return None


def _evaluate(job: tuple[str, str, int, int, str]) -> tuple[str, str, dict]:
    env_id, observability, episodes, seed, path = job
    from lgrl_trainer.grounding.executor import ScriptedExecutor
    from lgrl_trainer.planning.local_planner import LocalPlanner
    from lgrl_trainer.tools.evaluate import evaluate_env

    with contextlib.redirect_stdout(io.StringIO()):
        summary = evaluate_env(env_id, episodes, seed, observability, ScriptedExecutor(observability=observability), LocalPlanner())
    row = asdict(summary)
    Path(path).write_text(json.dumps(row, indent=1) + "\n")
    return env_id, observability, row


def _jobs(args: argparse.Namespace, envs: list[str], folder: Path) -> list[tuple[str, str, int, int, str]]:
    views = [("partial", args.episodes)] + ([("full", args.full_episodes)] if args.full_episodes > 0 else [])
    out = []
    for env_id in envs:
        for observability, episodes in views:
            path = folder / f"{env_id}.{observability}.json"
            if path.exists() and json.loads(path.read_text()).get("episodes") == episodes:
                continue  # done by an earlier run
            out.append((env_id, observability, episodes, args.seed, str(path)))
    return out


def run(args: argparse.Namespace) -> int:
    envs = [e.strip() for e in args.env.split(",")] if args.env else registry_envs()
    unknown = [e for e in envs if e not in gym.registry]
    if unknown:
        print(f"lgrl-trainer coverage: unknown env {', '.join(unknown)}", file=sys.stderr)
        return 2
    if args.episodes < 1 or args.full_episodes < 0 or args.jobs < 1:
        print("lgrl-trainer coverage: --episodes and --jobs must be at least 1, --full-episodes at least 0", file=sys.stderr)
        return 2
    folder = args.out / "envs"
    folder.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    refused = {}
    for env_id in envs:
        reason = refusal(env_id)
        if reason is not None:
            refused[env_id] = reason
    planned = [e for e in envs if e not in refused]
    jobs = _jobs(args, planned, folder)
    log.info("%d envs: %d refused, %d (env, view) evaluations to run", len(envs), len(refused), len(jobs))
    if jobs:
        with multiprocessing.get_context("spawn").Pool(min(args.jobs, len(jobs))) as pool:
            for env_id, observability, row in pool.imap_unordered(_evaluate, jobs):
                log.info("%s %s: success %.3f", env_id, observability, row["success_rate"])
    rows = {(r["env"], r["observability"]): r for r in _read_rows(folder, planned)}
    report = summarize(envs, refused, rows, args)
    report["wall_s"] = round(time.perf_counter() - start, 1)
    (args.out / "coverage.json").write_text(json.dumps(report, indent=1) + "\n")
    (args.out / "coverage.md").write_text(markdown(report))
    t = report["totals"]
    print(f"{t['covered']}/{t['envs']} envs at >= {TARGET} success (partial view), {t['share']:.1%}; "
          f"{t['refused']} refused, {t['short']} short; tables in {args.out}")
    return 0


def _read_rows(folder: Path, envs: list[str]) -> list[dict]:
    rows = []
    for env_id in envs:
        for observability in ("partial", "full"):
            path = folder / f"{env_id}.{observability}.json"
            if path.exists():
                rows.append(json.loads(path.read_text()))
    return rows


def summarize(envs: list[str], refused: dict[str, str], rows: dict[tuple[str, str], dict], args: argparse.Namespace) -> dict:
    """The report: per env its partial and full results (or its refusal), and the totals."""
    per_env = []
    for env_id in envs:
        entry: dict = {"env": env_id}
        if env_id in refused:
            entry["refused"] = refused[env_id]
        for observability in ("partial", "full"):
            if (env_id, observability) in rows:
                entry[observability] = rows[(env_id, observability)]
        partial = entry.get("partial")
        entry["covered"] = bool(partial and partial["success_rate"] >= TARGET)
        per_env.append(entry)
    covered = sum(e["covered"] for e in per_env)
    return {
        "target": TARGET,
        "episodes": {"partial": args.episodes, "full": args.full_episodes},
        "seed": args.seed,
        "agent": "scripted",
        "backend": "rule",
        "totals": {
            "envs": len(envs),
            "covered": covered,
            "share": covered / len(envs) if envs else 0.0,
            "refused": len(refused),
            "short": sum(1 for e in per_env if not e["covered"] and "refused" not in e),
        },
        "envs": per_env,
    }


def _cell(r: dict | None) -> str:
    if r is None:
        return "| - | - | - | - "
    lo, hi = r["ci95"]
    return f"| {r['success_rate']:.3f} | [{lo:.3f}, {hi:.3f}] | {r['avg_steps']:.1f} | {r['planner_calls_per_episode']:.1f} "


def markdown(report: dict) -> str:
    t = report["totals"]
    eps = report["episodes"]
    lines = [
        "# Coverage: rule planner + scripted executor on every MiniGrid-/BabyAI- env",
        "",
        f"Made by `make coverage` (`lgrl-trainer coverage`): {eps['partial']} episodes per env under partial view and "
        f"{eps['full']} under full view, seeds from {report['seed']} (untuned). Covered: success >= {report['target']} "
        "under partial view. CI: Wilson 95%. Steps: average over all episodes. Calls: planner calls per episode.",
        "",
        f"**{t['covered']} of {t['envs']} envs covered ({t['share']:.1%})**; {t['refused']} refused, {t['short']} short.",
        "",
        "| env | partial success | CI | steps | calls | full success | CI | steps | calls |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for e in report["envs"]:
        if "refused" in e:
            continue
        mark = "" if e["covered"] else " (short)"
        lines.append(f"| {e['env']}{mark} {_cell(e.get('partial'))}{_cell(e.get('full'))}|")
    lines += ["", "## Refused", "", "| env | reason |", "|---|---|"]
    for e in report["envs"]:
        if "refused" in e:
            lines.append(f"| {e['env']} | {e['refused'].replace('|', '/')} |")
    return "\n".join(lines) + "\n"
