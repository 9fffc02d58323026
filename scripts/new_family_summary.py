"""Summary of the new-family runs (issue 18, deliverable 5): per env and method, the rolling
success rate and episode length at a few frame counts, and the wall time; from each run's log.csv.

    python scripts/new_family_summary.py results/new_family > results/new_family/summary.md
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

MARKS = (100_000, 200_000, 300_000, 400_000, 500_000, 600_000)


def _at(rows: list[dict], frames: int) -> dict | None:
    done = [r for r in rows if int(r["frames"]) <= frames]
    return done[-1] if done and int(done[-1]["frames"]) > frames - 4096 else None


def main(folder: Path) -> None:
    print("| env | method | " + " | ".join(f"{m // 1000}k" for m in MARKS) + " | subgoals/ep (last) | wall |")
    print("|---|---|" + "---|" * len(MARKS) + "---|---|")
    for env_dir in sorted(p for p in folder.iterdir() if p.is_dir() and p.name.startswith("MiniGrid-")):
        for log in sorted(env_dir.glob("*-s*.csv")):
            rows = list(csv.DictReader(log.open()))
            cells = []
            for m in MARKS:
                r = _at(rows, m)
                cells.append("-" if r is None else f"{float(r['charts/success_rate']):.3f} / {float(r['charts/episode_length']):.0f}")
            last = rows[-1]
            print(f"| {env_dir.name} | {log.stem} | " + " | ".join(cells)
                  + f" | {float(last['charts/subgoals_per_episode']):.2f} | {float(last['time/elapsed_s']) / 60:.0f} min |")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
