"""lgrl training with every planner request delayed by the latency proxy, each latency over the
loopback FPS of the same run (ABBA order)."""

from __future__ import annotations

import logging
from dataclasses import asdict
from pathlib import Path

from lgrl_trainer.tools.bench.settings import BenchSettings, TrainFigures
from lgrl_trainer.tools.bench.training import combine, train_fps

log = logging.getLogger(__name__)


def latency_order(latencies: tuple[float, ...], repeats: int) -> list[tuple[int, float]]:
    """(repeat, latency) runs in ABBA order: 0 50 300, then 300 50 0, then again."""
    return [(k, lat) for k in range(repeats) for lat in (latencies if k % 2 == 0 else latencies[::-1])]


def latency_figures(s: BenchSettings, work_dir: Path, planner_url: str) -> dict:
    """lgrl training FPS with each planner request delayed by each of `s.planner_latency_ms`."""
    from lgrl_trainer.tools.latency_proxy import LatencyProxy

    latencies = tuple(sorted(set(s.planner_latency_ms) | {0.0}))
    runs: dict[float, list[TrainFigures]] = {lat: [] for lat in latencies}
    proxies = {lat: LatencyProxy(planner_url, lat, work_dir / f"proxy-{lat:g}ms.log").start() for lat in latencies if lat > 0}
    try:
        for k, lat in latency_order(latencies, s.repeats):
            url = proxies[lat].url if lat > 0 else planner_url
            log.info("training lgrl with the planner +%g ms away, run %d of %d", lat, k + 1, s.repeats)
            runs[lat].append(train_fps(s, "lgrl", work_dir / f"run-lgrl-{lat:g}ms-{k}", url))
    finally:
        for proxy in proxies.values():
            proxy.stop()
    figures = {lat: combine(rs) for lat, rs in runs.items()}
    key = lambda lat: f"{lat:g}"
    loopback = figures[0.0].fps
    return {
        "lgrl_fps_at_latency": {key(lat): f.fps for lat, f in figures.items()},
        "lgrl_over_loopback_at_latency": {key(lat): f.fps / loopback for lat, f in figures.items()},
        "latency": {key(lat): asdict(f) for lat, f in figures.items()},
        "latency_runs": {key(lat): [asdict(r) for r in rs] for lat, rs in runs.items()},
    }
