"""`lgrl-planner bench` at a tiny size: it runs end to end, its miss passes really miss (every
request a distinct key) and its hit passes really hit, and it reports what the client costs."""

from __future__ import annotations

import json
from pathlib import Path

from lgrl_planner.bench import tagged_bodies
from lgrl_planner.cli import main


def test_tagged_bodies_are_distinct_keys_on_the_same_worlds(worlds) -> None:
    bodies = tagged_bodies(worlds, 2 * len(worlds))
    assert len({b["world"]["env_id"] for b in bodies}) == len(bodies)
    first, again = bodies[0]["world"], bodies[len(worlds)]["world"]
    def strip(world: dict) -> dict:
        return {k: v for k, v in world.items() if k not in ("env_id", "step")}

    assert strip(first) == strip(again) == strip(worlds[0])


def test_bench_misses_then_hits_and_prices_the_client(tmp_path: Path, capsys) -> None:
    out = tmp_path / "bench.json"
    # Sizes large enough that each pass costs the planner several clock ticks (10 ms): its CPU is
    # read from /proc in ticks, and a fast machine did a 96-hit pass in under one.
    argv = ["bench", "--decisions", "768", "--batch-size", "64", "--requests", "384", "--clients", "4", "--json", str(out)]
    assert main(argv) == 0
    f = json.loads(out.read_text())
    assert (f["batch_miss_cached"], f["batch_hit_cached"]) == (0, 768)
    assert (f["plan_miss_cached"], f["plan_hit_cached"]) == (0, 384)
    assert (f["cache_misses"], f["cache_hits"]) == (768 + 384, 768 + 384)
    for prefix in ("batch_miss", "batch_hit", "plan_miss", "plan_hit"):
        assert f[f"{prefix}_decisions_per_s"] > 0
        assert f[f"{prefix}_client_cpu_ms_per_request"] > 0 and f[f"{prefix}_server_cpu_ms_per_decision"] > 0
    assert f["plan_hit_p50_ms"] <= f["plan_hit_p99_ms"]
    printed = capsys.readouterr().out
    assert "cache hits:" in printed and "ms CPU/request" in printed
