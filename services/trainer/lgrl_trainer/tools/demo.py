"""`make demo`: the main job on the embedded defaults, through the real entry points.

1. start `lgrl-planner serve` on 127.0.0.1 (rule backend, diskcache, SQLite, no key);
2. score the planner alone: `lgrl-trainer eval --agent scripted --planner-url ...`;
3. train a small `lgrl` agent briefly: `lgrl-trainer train --method lgrl --planner-url ...`;
4. evaluate it: `lgrl-trainer eval --checkpoint RUN_DIR --planner-url ...`;
5. print the table (success rate / average steps, as the paper's Table 2) and stop the planner.

    python -m lgrl_trainer.demo [--workdir .demo] [--frames 300000] [--episodes 200]

Everything the demo writes stays under --workdir; the planner's traces can be browsed at
http://127.0.0.1:PORT/ui while it runs (`--keep-planner` leaves it up at the end).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

from lgrl_trainer.planning.planner_process import PlannerProcess, console_script

SCRIPTED_ENVS = ("MiniGrid-UnlockPickup-v0", "MiniGrid-KeyCorridorS3R3-v0", "MiniGrid-DoorKey-8x8-v0", "BabyAI-GoToObj-v0")
TRAIN_ENV = "MiniGrid-DoorKey-5x5-v0"


def _run(step: str, cmd: list[str]) -> None:
    print(f"\n== {step}\n$ {' '.join(cmd)}", flush=True)
    code = subprocess.call(cmd)
    if code != 0:
        raise SystemExit(f"demo step failed ({step}): exit code {code}")


def _table(rows: list[dict]) -> str:
    head = f"{'env':<28} {'agent':<24} {'episodes':>8}  {'success / avg steps':>20}  {'95% CI':>15}"
    lines = [head, "-" * len(head)]
    for r in rows:
        ci = r.get("ci95") or (0.0, 1.0)
        lines.append(
            f"{r['env']:<28} {r['label']:<24} {r['episodes']:>8}  "
            f"{r['success_rate']:>9.3f} / {r['avg_steps']:<8.2f}  [{ci[0]:.3f}, {ci[1]:.3f}]"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m lgrl_trainer.demo", description=__doc__.split("\n")[0])
    parser.add_argument("--workdir", type=Path, default=Path(".demo"), help="where runs, planner data and JSON go")
    parser.add_argument("--frames", type=int, default=300_000, help=f"training budget on {TRAIN_ENV}")
    parser.add_argument("--episodes", type=int, default=200, help="episodes per evaluation")
    parser.add_argument("--keep-planner", action="store_true", help="leave the planner running at the end")
    args = parser.parse_args(argv)

    work = args.workdir
    run_dir = work / "runs" / "demo-lgrl"
    if run_dir.exists():
        shutil.rmtree(run_dir)  # a demo starts fresh; real runs use --resume
    work.mkdir(parents=True, exist_ok=True)
    trainer = console_script("lgrl-trainer")
    planner = PlannerProcess(work / "planner", log_level="WARNING", env={}).start()
    url = planner.url
    try:
        print(f"planner up at {url} (rule backend; traces at {url}/ui; log {planner.log_path})")
        scripted = work / "scripted.json"
        _run("the planner alone: rule subgoals + shortest-path executor",
             [trainer, "--log-level", "WARNING", "eval", "--agent", "scripted", "--env", ",".join(SCRIPTED_ENVS),
              "--episodes", str(args.episodes), "--planner-url", url, "--json", str(scripted)])
        _run(f"train a small lgrl agent on {TRAIN_ENV} (stops at 0.9 rolling success)",
             [trainer, "--log-level", "WARNING", "train", "--env", TRAIN_ENV, "--method", "lgrl",
              "--frames", str(args.frames), "--target-success", "0.9", "--seed", "1",
              "--planner-url", url, "--run-dir", str(run_dir)])
        trained = work / "policy.json"
        _run("evaluate the trained agent with the planner's subgoals",
             [trainer, "--log-level", "WARNING", "eval", "--checkpoint", str(run_dir), "--env", TRAIN_ENV,
              "--episodes", str(args.episodes), "--planner-url", url, "--json", str(trained)])
        rows = json.loads(scripted.read_text())
        rows = rows.get("results", [rows])
        for r in rows:
            r["label"] = "rule + scripted"
        policy = json.loads(trained.read_text())
        policy["label"] = "lgrl policy (trained)"
        print("\n== LGRL demo: success rate / average steps\n" + _table([*rows, policy]))
        print(f"\nrun dir: {run_dir}  (log.csv, TensorBoard in tb/)   traces: {url}/v1/traces?limit=5")
        if args.keep_planner:
            print(f"planner left running at {url} (pid {planner.proc.pid})")
    finally:
        if not args.keep_planner:
            planner.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
