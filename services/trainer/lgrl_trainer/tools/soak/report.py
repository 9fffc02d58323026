"""The soak's figures: the planner's memory and its bound, its /metrics counters, and the report table."""

from __future__ import annotations

import statistics
from pathlib import Path
from typing import Any

from lgrl_planner.bench import percentile
from lgrl_planner.loadgen import Connection, get_request

# The planner's memory grows until its bounded stores are full, then stays flat: the answer
# cache's memory tier and the prepared-key memo (20,000 entries each), diskcache's SQLite page
# cache (32 MiB) and memory map (64 MiB). Measured here: 58 MiB at boot, 121 after 20,000
# distinct decisions, 150 after 60,000, 150 after 80,000. The prefill gets there before the
# start figure, so the window measures the steady state.
PREFILL = 60_000


def proc_status_mib(pid: int, name: str) -> float:
    """A field of /proc/PID/status in MiB (VmRSS, RssAnon, ...); 0 when it cannot be read."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(name + ":"):
                return int(line.split()[1]) / 1024
    except (OSError, ValueError):
        pass
    return 0.0


def rss_bound_mib(start_mib: float) -> float:
    """The most the planner's RSS may grow during the window.

    After the prefill the bounded stores (see PREFILL) are full; what may still move is
    allocator and arena churn, SQLite's WAL and page reuse, and, with a short prefill (the test),
    the rest of those stores filling. A leak of even 1 KB per decision, at the hundreds of
    decisions/s this load makes, is 100+ MiB in five minutes: far past 25% of a ~150 MiB
    process plus 20 MiB.
    """
    return 0.25 * start_mib + 20.0


def parse_metrics(text: str) -> dict[str, Any]:
    """The planner's counters that say whether anything failed, from its Prometheus text."""
    out: dict[str, Any] = {"errors_by_status": {}, "http_5xx": 0, "http_requests": 0, "backend_errors": 0.0,
                           "invalid_answers": 0.0, "decisions": 0.0, "cache_hits": 0.0, "cache_misses": 0.0, "no_plan_answers": 0.0}  # fmt: skip
    for line in text.splitlines():
        if not line or line.startswith("#"):
            continue
        name_labels, _, value = line.rpartition(" ")
        name, _, labels = name_labels.partition("{")
        labels_d = dict(part.split("=", 1) for part in labels.rstrip("}").split(",") if "=" in part)
        labels_d = {k: v.strip('"') for k, v in labels_d.items()}
        v = float(value)
        if name == "lgrl_planner_errors_total":
            # += : the text may be several replicas' /metrics one after the other
            out["errors_by_status"][labels_d["status"]] = out["errors_by_status"].get(labels_d["status"], 0.0) + v
        elif name == "lgrl_planner_http_requests_total":
            out["http_requests"] += v
            out["http_5xx"] += v if labels_d.get("status", "").startswith("5") else 0
        elif name in ("lgrl_planner_backend_errors_total", "lgrl_planner_invalid_answers_total", "lgrl_planner_decisions_total",
                      "lgrl_planner_cache_hits_total", "lgrl_planner_cache_misses_total",
                      "lgrl_planner_no_plan_answers_total"):  # fmt: skip
            key = name.removeprefix("lgrl_planner_").removesuffix("_total")
            out[key] += v
    return out


async def fetch(port: int, path: str) -> bytes:
    async with Connection("127.0.0.1", port) as conn:
        return (await conn.check(get_request(path, f"127.0.0.1:{port}"))).body


def _latency(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50_ms": None, "p99_ms": None}
    return {"p50_ms": statistics.median(values), "p99_ms": percentile(values, 0.99)}


def report_table(r: dict[str, Any]) -> str:
    lg, tr, pl = r["loadgen"], r["trainers"], r["planner"]
    met, avg = pl["metrics"], r["load_avg_end"]

    def lat(d: dict[str, Any]) -> str:
        return "-" if d["p50_ms"] is None else f"{d['p50_ms']:.1f} / {d['p99_ms']:.1f}"

    exits = [w["exit_code"] for w in tr["per_worker"]]
    head = f"  {'source':<16}{'decisions':>11}{'per s':>9}{'failed':>8}{'no plan':>9}"
    rows = [
        (f"load test: {r['duration_s']:.0f} s measured after {r['warmup_s']:.0f} s warm-up, {r['cpus']} CPUs, "
         f"load average at the end {avg[0]:.2f} / {avg[1]:.2f} / {avg[2]:.2f}"),
        head,
        (f"  {'load generator':<16}{lg['decisions']:>11}{lg['decisions_per_s']:>9.1f}{lg['failed']:>8}{lg['no_plan']:>9}   "
         f"latency p50 / p99 ms: /v1/plan {lat(lg['plan'])}, /v1/plan/batch of {lg['batch']['size']} {lat(lg['batch'])}"),
        (f"  {'trainers x' + str(tr['workers']):<16}{tr['decisions']:>11}{tr['decisions_per_s']:>9.1f}{tr['failed']:>8}"
         f"{tr['no_plan']:>9}   exits {exits} ({'all clean' if tr['all_clean'] else 'NOT all clean'})"),
        (f"  load generator: {lg['plan_requests']} /v1/plan + {lg['batch_requests']} /v1/plan/batch requests on "
         f"{lg['clients']} connections, {100 * lg['cached_share']:.0f}% of decisions cache hits"),
        (f"  planner VmRSS: {pl['rss_start_mib']:.1f} MiB at start, {pl['rss_end_mib']:.1f} at end (max {pl['rss_max_mib']:.1f}), "
         f"growth {pl['rss_growth_mib']:+.1f} MiB, bound {pl['rss_bound_mib']:.1f}; RssAnon {pl['rss_anon_start_mib']:.1f} -> "
         f"{pl['rss_anon_end_mib']:.1f} MiB"),
        (f"  planner /metrics: error items by status {met['errors_by_status'] or '{}'}, HTTP 5xx {met['http_5xx']:.0f} of "
         f"{met['http_requests']:.0f} requests, backend errors {met['backend_errors']:.0f}; "
         f"failed decisions by these counters {pl['failed_per_metrics']:.0f}"),
        "  checks: " + ", ".join(f"{k} {'ok' if v else 'FAILED'}" for k, v in r["checks"].items()),
    ]
    return "\n".join(rows)
