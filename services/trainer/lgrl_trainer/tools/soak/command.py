"""`lgrl-trainer soak`: one load test from start to report (see lgrl_trainer.tools.soak for the timeline)."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lgrl_trainer.planning.planner_process import PlannerProcess
from lgrl_trainer.tools.soak.loadgen import (
    LOADGEN_ENVS,
    MAX_FAILURE_SAMPLES,
    LoadGenerator,
    LoadStats,
    make_worlds,
    plannable,
    prefill,
)
from lgrl_trainer.tools.soak.report import PREFILL, _latency, fetch, parse_metrics, proc_status_mib, report_table, rss_bound_mib
from lgrl_trainer.tools.soak.workers import DEFAULT_ENV, STOP_GRACE_S, TrainerWorker, WorkerTotals

log = logging.getLogger(__name__)

def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, default=300.0, help="measured seconds, after the warm-up (default 300)")
    p.add_argument("--warmup", type=float, default=20.0, help="seconds of load after the trainers are up, before the start RSS (default 20)")
    p.add_argument("--prefill", type=int, default=PREFILL, help=f"distinct decisions sent first, to fill the planner's bounded caches (default {PREFILL})")
    p.add_argument("--planner-memory-entries", type=int, default=None,
                   help="the planner's in-memory bound (LGRL_PLANNER_CACHE_MEMORY_ENTRIES; default its own): "
                        "a short run with a small bound fills it in a short prefill")
    p.add_argument("--workers", type=int, default=4, help="trainer subprocesses (default 4)")
    p.add_argument("--replicas", type=int, default=1, help="planner replicas; trainers and load spread over them (default 1)")
    p.add_argument("--cache-url", default=None, help="LGRL_PLANNER_CACHE_URL of every replica (redis://...); default diskcache")
    p.add_argument("--trace-url", default=None, help="LGRL_PLANNER_TRACE_URL of every replica (postgresql://...); default SQLite")
    p.add_argument("--clients", type=int, default=16, help="load generator connections, one request in flight each (default 16)")
    p.add_argument("--env", default=DEFAULT_ENV, help=f"the trainers' env(s), comma-separated (default {DEFAULT_ENV})")
    p.add_argument("--num-envs", type=int, default=16, help="envs per trainer (default 16)")
    p.add_argument("--rollout-len", type=int, default=32, help="steps per env per update (default 32)")
    p.add_argument("--batch-share", type=float, default=0.2, help="share of load generator requests sent to /v1/plan/batch (default 0.2)")
    p.add_argument("--batch-size", type=int, default=32, help="decisions per load generator batch (default 32)")
    p.add_argument("--miss-share", type=float, default=0.25, help="share of load generator decisions with a key never sent before (default 0.25)")
    p.add_argument("--timeout", type=float, default=10.0, help="load generator: seconds before a request counts as failed (default 10)")
    p.add_argument("--work-dir", type=Path, default=None, help="planner data and trainer run dirs (default: a temporary dir, removed)")
    p.add_argument("--json", type=Path, default=None, help="also write the report here")
    p.add_argument("--seed", type=int, default=0)


@dataclass
class _Observed:
    """What one run saw, gathered for the report."""

    worlds: int
    phases: list[LoadStats]  # the world check, the warm-up, the window: failures count in all
    measured: LoadStats = field(default_factory=LoadStats)
    warmup_s: float = 0.0
    window_s: float = 0.0
    rss_start: float = 0.0
    rss_end: float = 0.0
    rss_anon_start: float = 0.0  # RssAnon: the heap, without the file pages SQLite maps
    rss_anon_end: float = 0.0
    before: list[WorkerTotals] = field(default_factory=list)  # trainers' log.csv sums at the window's start
    after: list[WorkerTotals] = field(default_factory=list)  # ... at its end
    final: list[WorkerTotals] = field(default_factory=list)  # ... once they exited
    metrics: dict[str, Any] = field(default_factory=dict)
    load_avg: tuple[float, float, float] = (0.0, 0.0, 0.0)


class Soak:
    """One load test; run() returns the report."""

    def __init__(self, args: argparse.Namespace, work_dir: Path) -> None:
        self.args = args
        self.work_dir = work_dir
        env = {} if args.planner_memory_entries is None else {"LGRL_PLANNER_CACHE_MEMORY_ENTRIES": str(args.planner_memory_entries)}
        env |= {k: v for k, v in (("LGRL_PLANNER_CACHE_URL", args.cache_url), ("LGRL_PLANNER_TRACE_URL", args.trace_url)) if v}
        # Replicas share the stores the URLs name; without URLs each would keep its own data dir.
        self.planners = [PlannerProcess(work_dir / (f"planner-{i}" if i else "planner"), log_level="WARNING", env=env)
                         for i in range(args.replicas)]
        self.planner = self.planners[0]  # the one whose memory is sampled
        self.workers: list[TrainerWorker] = []
        self.rss_samples: list[tuple[float, float]] = []
        self._died: set[int] = set()

    async def run(self) -> dict[str, Any]:
        args = self.args
        with contextlib.ExitStack() as planners:
            for planner in self.planners:
                planners.enter_context(planner)
            urls = ",".join(p.url for p in self.planners)  # a trainer spreads over the replicas
            self.workers = [TrainerWorker(i, urls, self.work_dir / f"trainer-{i}", args) for i in range(args.workers)]
            for worker in self.workers:
                worker.start()
            try:
                return await self._load()
            finally:
                for worker in self.workers:  # on an error: do not leave trainers behind
                    if worker.proc is not None and worker.exited() is None:
                        worker.signal_stop()
                        worker.wait_stopped(STOP_GRACE_S)

    async def _load(self) -> dict[str, Any]:
        args = self.args
        t_start = time.monotonic()
        worlds = await asyncio.to_thread(make_worlds, LOADGEN_ENVS, 16, args.seed)
        worlds, check_stats = await plannable(self.planner.port, worlds)
        log.info("load generator: %d worlds the rule planner can plan for", len(worlds))
        await prefill(self.planner.port, worlds, args.prefill, check_stats)
        # The load generator starts once the trainers are up: on two cores it would slow their start.
        await self._trainers_up(t_start)
        gen = LoadGenerator([p.port for p in self.planners], worlds, args)
        seen = _Observed(worlds=len(worlds), phases=[check_stats, gen.stats])
        stop = asyncio.Event()
        tasks = [asyncio.create_task(gen.client_loop(stop)) for _ in range(args.clients)]
        try:
            await self._watch(time.monotonic(), args.warmup, sample=False)
            seen.warmup_s = time.monotonic() - t_start
            seen.rss_start, seen.rss_anon_start = self.planner.rss_mib(), self._anon_mib()
            seen.before = [w.totals() for w in self.workers]
            gen.stats = seen.measured
            seen.phases.append(seen.measured)
            t0 = time.monotonic()
            log.info("warm-up done after %.0f s (planner RSS %.1f MiB); measuring for %.0f s", seen.warmup_s, seen.rss_start, args.duration)
            await self._watch(t0, args.duration)
            seen.rss_end, seen.rss_anon_end = self.planner.rss_mib(), self._anon_mib()
            seen.after = [w.totals() for w in self.workers]
        finally:
            stop.set()
            await asyncio.gather(*tasks)
        seen.window_s = time.monotonic() - t0
        seen.load_avg = os.getloadavg()
        for worker in self.workers:  # SIGTERM to all first: they stop in parallel
            worker.signal_stop()
        await asyncio.gather(*(asyncio.to_thread(w.wait_stopped, STOP_GRACE_S) for w in self.workers))
        seen.metrics = parse_metrics("\n".join([(await fetch(p.port, "/metrics")).decode() for p in self.planners]))
        seen.final = [w.totals() for w in self.workers]
        return self._report(seen)

    def _anon_mib(self) -> float:
        return proc_status_mib(self.planner.proc.pid, "RssAnon") if self.planner.proc is not None else 0.0

    async def _trainers_up(self, t_start: float, timeout_s: float = 300.0) -> None:
        """Until every trainer has logged an update; one that exits or logs nothing in time fails the run."""
        while not all(w.totals().updates > 0 for w in self.workers):
            dead = [w for w in self.workers if w.exited() is not None]
            if dead:
                raise RuntimeError(f"trainer {dead[0].index} exited with {dead[0].exited()} before its first update:\n{dead[0].tail()}")
            if time.monotonic() - t_start > timeout_s:
                raise RuntimeError(f"a trainer logged no update within {timeout_s:.0f} s; see the trainer-*.log files in the work dir")
            await asyncio.sleep(0.5)

    async def _watch(self, t0: float, duration_s: float, *, sample: bool = True) -> None:
        """duration_s of load (the warm-up, the window: planner RSS sampled every second); trainers
        that die are logged (and fail the run: they are not alive at the stop)."""
        while (elapsed := time.monotonic() - t0) < duration_s:
            if sample:
                self.rss_samples.append((elapsed, self.planner.rss_mib()))
            for w in self.workers:
                if w.exited() is not None and w.index not in self._died:
                    log.error("trainer %d exited with %s during the window:\n%s", w.index, w.exited(), w.tail())
                    self._died.add(w.index)
            await asyncio.sleep(min(1.0, duration_s - elapsed))
        if sample:
            self.rss_samples.append((time.monotonic() - t0, self.planner.rss_mib()))

    def _report(self, seen: _Observed) -> dict[str, Any]:
        args, m, window = self.args, seen.measured, seen.window_s
        loadgen_failed = sum(s.failed for s in seen.phases)
        loadgen = {
            "plan_requests": m.plan_requests,
            "batch_requests": m.batch_requests,
            "decisions": m.decisions,
            "decisions_per_s": m.decisions / window,
            "cached_share": m.cached / m.decisions if m.decisions else 0.0,
            "no_plan": m.no_plan,
            "failed": loadgen_failed,  # over the world check, the warm-up and the window
            "failures": [f for s in seen.phases for f in s.failures][:MAX_FAILURE_SAMPLES],
            "plan": _latency(m.plan_ms),
            "batch": {**_latency(m.batch_ms), "size": args.batch_size},
            "clients": args.clients,
            "miss_share": args.miss_share,
            "worlds": seen.worlds,
        }
        workers = [self._worker_report(w, b, a, f) for w, b, a, f in zip(self.workers, seen.before, seen.after, seen.final)]
        in_window = sum(x["decisions_in_window"] for x in workers)
        trainers = {
            "workers": len(workers),
            "env": args.env,
            "decisions": in_window,
            "decisions_per_s": in_window / window,
            "failed": sum(x["failed"] for x in workers),  # over each trainer's whole run
            "no_plan": sum(x["no_plan"] for x in workers),
            "all_clean": all(x["clean_exit"] for x in workers),
            "per_worker": workers,
        }
        # Every error item the planner answered is a no-plan answer or a failure. The planner counts
        # its no-plan answers itself: a trainer stopped at the end of the window may not have
        # logged the last one it got, so the clients' counts can be short by a few.
        no_plan_seen = sum(s.no_plan for s in seen.phases) + trainers["no_plan"]
        planner_failed = sum(seen.metrics["errors_by_status"].values()) - seen.metrics["no_plan_answers"]
        growth = seen.rss_end - seen.rss_start
        step = max(1, len(self.rss_samples) // 10)
        planner = {
            "rss_start_mib": seen.rss_start, "rss_end_mib": seen.rss_end, "rss_growth_mib": growth,
            "rss_anon_start_mib": seen.rss_anon_start, "rss_anon_end_mib": seen.rss_anon_end, "prefill": args.prefill,
            "rss_max_mib": max(r for _, r in self.rss_samples), "rss_bound_mib": rss_bound_mib(seen.rss_start),
            "rss_samples": [[round(t, 1), round(r, 1)] for t, r in self.rss_samples[::step]],
            "metrics": seen.metrics, "failed_per_metrics": planner_failed, "no_plan_seen_by_clients": no_plan_seen,
        }  # fmt: skip
        checks = {
            "no_failed_decisions": loadgen_failed == 0 and trainers["failed"] == 0 and planner_failed == 0,
            "trainers_clean": trainers["all_clean"],
            "loadgen_decisions": m.decisions > 0,
            "trainer_decisions": in_window > 0,
            "rss_within_bound": growth <= planner["rss_bound_mib"],
        }
        return {
            "duration_s": window,
            "warmup_s": seen.warmup_s,
            "cpus": os.cpu_count(),
            "load_avg_end": [round(x, 2) for x in seen.load_avg],
            "failed_decisions": loadgen_failed + trainers["failed"],
            # Where the planner ran: replicas, and which stores they shared (URLs left out: passwords).
            "replicas": len(self.planners),
            "stores": {"cache": "redis" if args.cache_url else "diskcache", "traces": "postgres" if args.trace_url else "sqlite"},
            "loadgen": loadgen,
            "trainers": trainers,
            "planner": planner,
            "checks": checks,
            "passed": all(checks.values()),
        }

    @staticmethod
    def _worker_report(w: TrainerWorker, before: WorkerTotals, after: WorkerTotals, final: WorkerTotals) -> dict[str, Any]:
        retries = w.outage_retries()
        return {
            "index": w.index, "updates": final.updates, "decisions_in_window": after.requests - before.requests,
            "decisions_total": final.requests, "failed": final.errors + retries, "plan_errors": final.errors,
            "outage_retries": retries, "no_plan": final.no_plan, "alive_until_stop": w.alive_until_stop,
            "exit_code": w.exit_code, "clean_exit": w.clean_exit,
        }  # fmt: skip


def run_soak(args: argparse.Namespace) -> dict[str, Any]:
    """The load test with these arguments; its report (see Soak._report)."""
    if args.work_dir is not None:
        args.work_dir.mkdir(parents=True, exist_ok=True)
        return asyncio.run(Soak(args, args.work_dir).run())
    with tempfile.TemporaryDirectory(prefix="lgrl-soak-") as tmp:
        return asyncio.run(Soak(args, Path(tmp)).run())


def run(args: argparse.Namespace) -> int:
    result = run_soak(args)
    print(report_table(result))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    if not result["passed"]:
        log.error("load test failed: %s", ", ".join(k for k, v in result["checks"].items() if not v))
        return 1
    return 0
