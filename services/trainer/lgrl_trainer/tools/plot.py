"""`lgrl-trainer plot`: learning curves in the style of the paper's Figure 3.

    lgrl-trainer plot --runs lgrl=runs/a/seed1,runs/a/seed2 --runs base=runs/b/seed1,runs/b/seed2 \\
        --metric charts/return --out results/convergence/unlockpickup/return.png [--smooth 5] [--band minmax]

One line per method (`NAME=DIR[,DIR...]`; a DIR is a run directory holding `log.csv`, or a CSV
file with the same columns), the mean over its seeds with a shaded band (min-max or +-1 std).
Each seed's curve is first smoothed (trailing mean over `--smooth` logged updates), then linearly
interpolated onto one frames grid per method that spans only the frames every seed has reached,
so no seed is extrapolated. The aggregated curves are also written as CSV beside the PNG
(method, frames, mean, std, min, max, seeds).
"""

from __future__ import annotations

import argparse
import csv
import io
import logging
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lgrl_trainer.runs.run_log import complete_text

log = logging.getLogger(__name__)

BANDS = ("minmax", "std")
# One colour per method in every figure, so plots of different experiments read alike.
METHOD_COLOURS: dict[str, str] = {
    "base": "tab:blue",
    "reasoning-only": "tab:orange",
    "lgrl": "tab:red",
    "no-guidance": "tab:green",
}
METRIC_LABELS: dict[str, str] = {
    "charts/return": "average return",
    "charts/success_rate": "success rate",
    "charts/episode_length": "episode length",
}


class PlotError(ValueError):
    """A run or metric that cannot be plotted; the message says which and why."""


@dataclass
class Curve:
    """One seed's metric against frames, frames strictly increasing."""

    source: str
    frames: np.ndarray
    values: np.ndarray


@dataclass
class Aggregate:
    """One method's curve over seeds on a common frames grid."""

    name: str
    frames: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    low: np.ndarray
    high: np.ndarray
    seeds: int

    def band(self, kind: str) -> tuple[np.ndarray, np.ndarray]:
        if kind == "std":
            return self.mean - self.std, self.mean + self.std
        return self.low, self.high


def log_path(run: Path) -> Path:
    """A run directory's `log.csv`, or the CSV file itself."""
    return run / "log.csv" if run.is_dir() else run


def episodes_column(metric: str) -> str:
    """The episode count that --min-episodes reads for `metric`: a per-env metric
    (`env/<env id>/...`) counts that env's episodes only."""
    return f"{metric.rsplit('/', 1)[0]}/episodes" if metric.startswith("env/") else "charts/episodes"


def metric_label(metric: str) -> str:
    if metric.startswith("env/"):
        env_id, name = metric.removeprefix("env/").rsplit("/", 1)
        return f"{METRIC_LABELS.get('charts/' + name, name)}, {env_id}"
    return METRIC_LABELS.get(metric, metric)


def read_curve(run: Path, metric: str, min_episodes: int = 0) -> Curve:
    """`metric` against frames; with `min_episodes`, only rows logged once that many episodes
    had ended (a rolling mean over a window that is not full yet swings: one lucky episode is 1.0)."""
    path = log_path(run)
    if not path.exists():
        raise PlotError(f"{path} does not exist: expected a run directory with log.csv or a CSV file")
    reader = csv.DictReader(io.StringIO(complete_text(path)))  # a run may still be writing its last row
    if reader.fieldnames is None or "frames" not in reader.fieldnames or metric not in reader.fieldnames:
        raise PlotError(f"{path} has no 'frames' or {metric!r} column (columns: {reader.fieldnames})")
    count = episodes_column(metric)
    if min_episodes and count not in reader.fieldnames:
        raise PlotError(f"{path} has no {count!r} column, which --min-episodes needs")
    # A blank is a per-env mean while that env's window is still empty: no point to draw.
    rows = [(float(r["frames"]), float(r[metric])) for r in reader
            if r[metric] != "" and (not min_episodes or int(r[count]) >= min_episodes)]
    if not rows:
        raise PlotError(f"{path} has no rows yet" + (f" with {min_episodes} episodes ended" if min_episodes else ""))
    # Later rows win on equal frames (a resumed run rewrites updates after its checkpoint).
    by_frames = dict(rows)
    frames = np.array(sorted(by_frames), dtype=float)
    return Curve(str(path), frames, np.array([by_frames[x] for x in frames], dtype=float))


def smooth(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over the last `window` values (fewer at the start); window 1 is the identity."""
    if window < 1:
        raise PlotError(f"--smooth must be >= 1, got {window}")
    cumsum = np.concatenate([[0.0], np.cumsum(values, dtype=float)])
    idx = np.arange(1, len(values) + 1)
    start = np.maximum(idx - window, 0)
    return (cumsum[idx] - cumsum[start]) / (idx - start)


def aggregate(name: str, curves: list[Curve], points: int = 200) -> Aggregate:
    """Mean, std, min and max over seeds, each seed interpolated onto `points` frames between the
    latest first frame and the earliest last frame of the seeds."""
    if not curves:
        raise PlotError(f"{name}: no runs")
    lo = max(float(c.frames[0]) for c in curves)
    hi = min(float(c.frames[-1]) for c in curves)
    if hi < lo:
        raise PlotError(f"{name}: the runs share no frames range ({', '.join(c.source for c in curves)})")
    grid = np.linspace(lo, hi, points if hi > lo else 1)
    stacked = np.stack([np.interp(grid, c.frames, c.values) for c in curves])
    return Aggregate(name, grid, stacked.mean(0), stacked.std(0), stacked.min(0), stacked.max(0), len(curves))


def parse_run_spec(spec: str) -> tuple[str, list[Path]]:
    name, sep, dirs = spec.partition("=")
    paths = [Path(d) for d in dirs.split(",") if d.strip()]
    if not sep or not name.strip() or not paths:
        raise PlotError(f"--runs {spec!r}: expected NAME=DIR[,DIR...]")
    return name.strip(), paths


def write_csv(aggregates: list[Aggregate], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["method", "frames", "mean", "std", "min", "max", "seeds"])
        for a in aggregates:
            for row in zip(a.frames, a.mean, a.std, a.low, a.high):
                writer.writerow([a.name, int(round(row[0])), *(f"{v:.6g}" for v in row[1:]), a.seeds])


def draw(aggregates: list[Aggregate], out: Path, metric: str, title: str | None, band: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    for i, a in enumerate(aggregates):
        colour = METHOD_COLOURS.get(a.name, f"C{(i + 4) % 10}")
        ax.plot(a.frames, a.mean, color=colour, linewidth=1.6, label=f"{a.name} (n={a.seeds})")
        low, high = a.band(band)
        ax.fill_between(a.frames, low, high, color=colour, alpha=0.2, linewidth=0)
    ax.set_xlabel("frames")
    ax.set_ylabel(metric_label(metric))
    ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=9)
    spread = "min-max over seeds" if band == "minmax" else "mean +- 1 std over seeds"
    ax.set_title(f"{title}\n({spread})" if title else spread, fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)


def plot(
    runs: list[tuple[str, list[Path]]],
    out: Path,
    metric: str = "charts/return",
    smooth_window: int = 1,
    points: int = 200,
    band: str = "minmax",
    title: str | None = None,
    csv_out: Path | None = None,
    min_episodes: int = 0,
) -> list[Aggregate]:
    """Aggregate every method's runs, draw the PNG at `out` and write the CSV (default: `out` as .csv)."""
    if band not in BANDS:
        raise PlotError(f"unknown band {band!r}; choose one of {', '.join(BANDS)}")
    if points < 2:
        raise PlotError(f"--points must be >= 2, got {points}")
    aggregates = []
    for name, paths in runs:
        curves = [read_curve(p, metric, min_episodes) for p in paths]
        curves = [Curve(c.source, c.frames, smooth(c.values, smooth_window)) for c in curves]
        aggregates.append(aggregate(name, curves, points))
    draw(aggregates, out, metric, title, band)
    write_csv(aggregates, csv_out or out.with_suffix(".csv"))
    return aggregates


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--runs", action="append", required=True, metavar="NAME=DIR[,DIR...]",
                        help="one method: its name and its seeds' run dirs (or log CSVs); repeat per method")
    parser.add_argument("--metric", default="charts/return",
                        help="log.csv column to plot (default charts/return; a run over several envs also has env/<env id>/success_rate, ...)")
    parser.add_argument("--out", type=Path, required=True, help="PNG to write; the aggregated CSV goes beside it")
    parser.add_argument("--csv", type=Path, default=None, help="aggregated CSV (default: --out with .csv)")
    parser.add_argument("--title", default=None)
    parser.add_argument("--smooth", type=int, default=1, help="trailing mean over this many logged updates per seed (default 1: none)")
    parser.add_argument("--band", choices=BANDS, default="minmax", help="shaded spread over seeds (default minmax)")
    parser.add_argument("--points", type=int, default=200, help="frames grid points per method (default 200)")
    parser.add_argument("--min-episodes", type=int, default=0, metavar="N",
                        help="leave out rows logged before N episodes had ended, e.g. the rolling window's 200 (default 0: none)")


def run(args: argparse.Namespace) -> int:
    try:
        runs = [parse_run_spec(s) for s in args.runs]
        if args.min_episodes < 0:
            raise PlotError(f"--min-episodes must be >= 0, got {args.min_episodes}")
        aggregates = plot(runs, args.out, args.metric, args.smooth, args.points, args.band, args.title, args.csv,
                          args.min_episodes)
    except PlotError as exc:
        print(f"lgrl-trainer plot: {exc}", file=sys.stderr)
        return 2
    for a in aggregates:
        log.info("%s: %d seeds, frames %d-%d, final mean %.4f", a.name, a.seeds, a.frames[0], a.frames[-1], a.mean[-1])
    print(f"wrote {args.out} and {args.csv or args.out.with_suffix('.csv')}")
    return 0
