"""`python -m lgrl_trainer.demo`: the rule planner and the scripted executor on a few envs, under
both observabilities, as one table (what `make demo` shows first).

    python -m lgrl_trainer.demo [--episodes N] [--env ENV,...]
"""

from __future__ import annotations

import argparse
import sys

from lgrl_trainer.evaluate import evaluate_env, format_table
from lgrl_trainer.executor import ScriptedExecutor
from lgrl_trainer.local_planner import LocalPlanner

DEMO_ENVS = ("MiniGrid-UnlockPickup-v0", "MiniGrid-KeyCorridorS3R3-v0", "MiniGrid-DoorKey-8x8-v0", "BabyAI-GoToObj-v0")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m lgrl_trainer.demo", description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=200, help="episodes per env and observability (default 200)")
    parser.add_argument("--env", default=",".join(DEMO_ENVS), help="envs, separated by commas")
    args = parser.parse_args(argv)
    planner = LocalPlanner()
    rows = []
    for env_id in [e for e in args.env.split(",") if e]:
        for observability in ("full", "partial"):
            agent = ScriptedExecutor(observability=observability)
            rows.append(evaluate_env(env_id, args.episodes, 0, observability, agent, planner))
    print("Rule-based planner + scripted shortest-path executor (seeds 0..N-1):")
    print(format_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
