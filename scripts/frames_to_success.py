"""Frames to a rolling success threshold, read from the trainers' `log.csv` files.

usage: python scripts/frames_to_success.py --threshold 0.9 --out summary.json NAME=RUN_DIR ...
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path


MIN_EPISODES = 200  # the trainer's rolling window (curriculum_window): a full window, not 1 lucky episode


def frames_to(rows: list[dict[str, str]], threshold: float, min_episodes: int = MIN_EPISODES) -> int | None:
    """Frames at the first update whose rolling success rate over a full window of episodes
    reaches `threshold`, else None."""
    for row in rows:
        if int(row["charts/episodes"]) >= min_episodes and float(row["charts/success_rate"]) >= threshold:
            return int(row["frames"])
    return None


def summarise(name: str, run_dir: Path, threshold: float) -> dict:
    with open(run_dir / "log.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise SystemExit(f"{run_dir / 'log.csv'} has no rows yet")
    last = rows[-1]
    return {
        "run": name,
        "run_dir": str(run_dir),
        "threshold": threshold,
        "frames_to_threshold": frames_to(rows, threshold),
        "frames_trained": int(last["frames"]),
        "final_success_rate": float(last["charts/success_rate"]),
        "final_episode_length": float(last["charts/episode_length"]),
        "mean_fps": sum(float(r["time/fps"]) for r in rows) / len(rows),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threshold", type=float, default=0.9)
    parser.add_argument("--out", type=Path)
    parser.add_argument("runs", nargs="+", help="NAME=RUN_DIR")
    args = parser.parse_args()
    results = [summarise(*spec.split("=", 1)[:1], Path(spec.split("=", 1)[1]), args.threshold) for spec in args.runs]
    for r in results:
        reached = r["frames_to_threshold"]
        print(f"{r['run']:>16}: {'not reached' if reached is None else f'{reached:,} frames'} to {args.threshold} "
              f"(trained {r['frames_trained']:,}; final success {r['final_success_rate']:.3f}, {r['mean_fps']:.0f} fps)")
    if args.out:
        args.out.write_text(json.dumps({"results": results}, indent=2) + "\n")


if __name__ == "__main__":
    main()
