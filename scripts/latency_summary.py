"""Issue 17's learning check, summarised: frames to 0.9 rolling success of the delayed-planner runs
against the loopback runs of results/convergence/unlockpickup/, and both groups' curves.

usage: python scripts/latency_summary.py --delay-ms 300 --seeds 1,2,3 --out results/latency
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from frames_to_success import frames_to  # noqa: E402  (the same rule as issue 4's check)

from lgrl_trainer.runs.run_log import training_seconds  # noqa: E402

LOOPBACK = Path("results/convergence/unlockpickup")
THRESHOLD = 0.9


def rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def run_summary(path: Path) -> dict:
    r = rows(path)
    last = r[-1]
    return {
        "log": str(path), "frames_trained": int(last["frames"]), "frames_to_0.9": frames_to(r, THRESHOLD),
        "final_rolling_success": float(last["charts/success_rate"]),
        "training_s": round(training_seconds(r), 1),
        "planner_late": sum(int(x.get("planner/late") or 0) for x in r),
        "planner_requests": sum(int(x["planner/requests"]) for x in r),
        "planner_standby_episodes": sum(int(x.get("planner/standby") or 0) for x in r),
        "planner_latency_ms_mean": sum(float(x["planner/latency_ms"]) for x in r) / len(r),
        "mean_fps": sum(float(x["time/fps"]) for x in r) / len(r),
    }


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--delay-ms", type=int, default=300)
    p.add_argument("--seeds", default="1,2,3")
    p.add_argument("--out", type=Path, default=Path("results/latency"))
    args = p.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    delayed = {s: run_summary(args.out / f"lgrl_{args.delay_ms}ms_seed{s}.csv") for s in seeds}
    loop = {s: run_summary(LOOPBACK / f"lgrl_seed{s}.csv") for s in (1, 2, 3)}
    spread = [v["frames_to_0.9"] for v in loop.values() if v["frames_to_0.9"] is not None]
    lo, hi = min(spread), max(spread)
    within = {s: v["frames_to_0.9"] is not None and v["frames_to_0.9"] <= hi for s, v in delayed.items()}
    done = all(v["frames_trained"] >= 2_000_000 for v in delayed.values())
    summary = {
        "check": f"UnlockPickup lgrl, planner +{args.delay_ms} ms per request: frames to {THRESHOLD} rolling success "
                 f"(200 episodes) within the loopback runs' spread",
        "delay_ms": args.delay_ms, "loopback_spread": [lo, hi], "all_runs_finished": done,
        "passes": all(within.values()), "within_spread": within,
        "delayed": delayed, "loopback": loop,
    }
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    fmt = lambda f: "never" if f is None else f"{f:,}"
    lines = [f"# Learning with a planner {args.delay_ms} ms away (issue 17)", "",
             f"UnlockPickup `lgrl`, rule planner behind `lgrl-trainer latency-proxy --delay-ms {args.delay_ms}`; "
             f"loopback runs from {LOOPBACK}/. Frames to {THRESHOLD} rolling success over 200 episodes.", "",
             "| planner | seed | frames trained | frames to 0.9 | final | late answers / requests | standby episodes |",
             "|---|---|---|---|---|---|---|"]
    for s, v in loop.items():
        lines.append(f"| loopback | {s} | {v['frames_trained']:,} | {fmt(v['frames_to_0.9'])} | {v['final_rolling_success']:.3f} | - | - |")
    for s, v in delayed.items():
        lines.append(f"| +{args.delay_ms} ms | {s} | {v['frames_trained']:,} | {fmt(v['frames_to_0.9'])} | "
                     f"{v['final_rolling_success']:.3f} | {v['planner_late']:,} / {v['planner_requests']:,} | {v['planner_standby_episodes']:,} |")
    lines += ["", f"Loopback spread {lo:,}-{hi:,} frames. Every delayed run within it (at or below {hi:,}): "
              f"{'yes' if summary['passes'] else 'no'}.", ""]
    if not done:  # frames to 0.9 is the first crossing: training on cannot move a run that has one
        reached = all(v["frames_to_0.9"] is not None for v in delayed.values())
        lines += [f"The delayed runs stopped before their 2M-frame budget "
                  f"({min(v['frames_trained'] for v in delayed.values()):,}-{max(v['frames_trained'] for v in delayed.values()):,} frames)"
                  + (f", each after it had reached {THRESHOLD}; frames to {THRESHOLD} is the first crossing, so more "
                     "training cannot change the check." if reached else "; a run that has not reached 0.9 yet is undecided."), ""]
    (args.out / "summary.md").write_text("\n".join(lines))
    for metric, name in (("charts/success_rate", "success"), ("charts/return", "return")):
        subprocess.run([sys.executable, "-m", "lgrl_trainer.cli", "--log-level", "WARNING", "plot",
                        "--runs", "loopback=" + ",".join(str(LOOPBACK / f"lgrl_seed{s}.csv") for s in (1, 2, 3)),
                        "--runs", f"+{args.delay_ms}ms=" + ",".join(str(args.out / f"lgrl_{args.delay_ms}ms_seed{s}.csv") for s in seeds),
                        "--metric", metric, "--min-episodes", "200", "--out", str(args.out / f"{name}.png"),
                        "--title", f"UnlockPickup lgrl: loopback vs +{args.delay_ms} ms planner"], check=True)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
