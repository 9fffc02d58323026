"""`lgrl-planner serve --workers 2`: /metrics counts what every worker answered, not only the
worker that happens to serve the scrape. Real processes: the uvicorn supervisor, two workers."""

from __future__ import annotations

import json
import re
from pathlib import Path

import httpx

from planner_server import running_planner  # tests/e2e helper

WORLDS = Path(__file__).resolve().parents[1] / "fixtures" / "worlds.json"
REQUESTS = 40
DECISIONS = re.compile(r'^lgrl_planner_decisions_total\{[^}]*\} ([0-9.e+]+)$', re.MULTILINE)


def _decisions(metrics_text: str) -> float:
    return sum(float(v) for v in DECISIONS.findall(metrics_text))


def test_metrics_sum_over_all_workers(tmp_path: Path) -> None:
    world = json.loads(WORLDS.read_text())["worlds"][0]
    argv = ["lgrl-planner", "serve", "--host", "127.0.0.1", "--port", "{port}", "--data-dir", "{data_dir}", "--workers", "2"]
    with running_planner(tmp_path, argv) as planner:
        for i in range(REQUESTS):
            # A connection of its own each time, so that the kernel spreads them over the workers.
            body = {"run_id": "metrics-test", "episode_id": f"ep-{i}", "world": world, "history": []}
            httpx.post(f"{planner.url}/v1/plan", json=body, timeout=30).raise_for_status()
        counts = [_decisions(httpx.get(f"{planner.url}/metrics", timeout=30).raise_for_status().text) for _ in range(8)]
        files = sorted(p.name for p in (planner.data_dir / "metrics").glob("*.db"))
    assert counts == [REQUESTS] * 8, f"decisions per scrape: {counts}"
    assert files, "no multiprocess metric files: the workers counted in memory only"
