"""`lgrl-trainer soak`: the load test. One planner, N trainer workers and a load generator, for
--duration seconds; it reports failed decisions, decisions/s, latency and the planner's memory.

    lgrl-trainer soak --duration 300 --workers 4 --clients 16 --json results/reliability/load.json

Timeline: `lgrl-planner serve` starts (rule backend, a data dir of its own) and N `lgrl-trainer
train` subprocesses start against it. Meanwhile --prefill decisions with distinct keys fill the
planner's bounded caches. Once every trainer has logged an update, the load generator (this
process, lgrl_planner.loadgen's keep-alive client on --clients connections) starts sending
/v1/plan and /v1/plan/batch requests built from real WorldStates of real envs; after --warmup
seconds of it the planner's VmRSS is the start figure and the measured window begins. At its
end the RSS is read again, the load generator stops, the trainers get SIGTERM and are waited
for, and the planner's /metrics are read.

A failed decision is a transport error, a timeout, a non-200 answer or one that does not parse
(load generator), an error item of a batch, or a retried outage (trainers). A PlanError whose
reason is that the rule planner has no plan for the world (the agent destroyed the box) is a
legitimate answer and is counted apart (`no_plan`). The exit status is 1 when any decision
failed, any trainer exited abnormally, either source made no decisions, or the RSS grew past
the bound (see rss_bound_mib).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import os
import random
import signal
import statistics
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lgrl_planner.bench import percentile
from lgrl_planner.loadgen import Connection, LoadgenError, get_request, post_request
from lgrl_shared.schemas import BatchPlanResponse, PlanError, PlanResponse
from pydantic import ValidationError

from lgrl_trainer.planning.planner_process import PlannerProcess, console_script
from lgrl_trainer.rl.vec_env import is_no_plan
from lgrl_trainer.runs.run_log import read_rows

log = logging.getLogger(__name__)

# The trainers' envs, half the slots each. Untrained agents seldom complete UnlockPickup's subgoals
# (10 decisions in 4,096 frames, measured) but do destroy its box (a rule "no plan" answer);
# GoToObject-6x6's short episodes give a decision every ~3 frames.
DEFAULT_ENV = "MiniGrid-GoToObject-6x6-N2-v0,MiniGrid-UnlockPickup-v0"
# The load generator's worlds: real envs, several missions and layouts.
LOADGEN_ENVS = ("MiniGrid-UnlockPickup-v0", "MiniGrid-KeyCorridorS3R3-v0", "MiniGrid-DoorKey-8x8-v0", "BabyAI-GoToObj-v0")
HIT_TAGS = 4  # keys per world that repeat (cache hits once seen); a miss gets a key never sent before
SIGTERM_EXIT = 128 + signal.SIGTERM  # train.py's exit code when stopped by SIGTERM, checkpoint saved
OUTAGE_MARK = "unreachable ("  # planner_client.HttpPlanner's warning on each failed attempt it retries
MAX_FAILURE_SAMPLES = 20
STOP_GRACE_S = 60.0  # a trainer stops after its current update and a checkpoint: seconds on a loaded machine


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
class LoadStats:
    """What the load generator saw in one phase (warm-up or the measured window)."""

    plan_requests: int = 0
    batch_requests: int = 0
    decisions: int = 0
    cached: int = 0
    no_plan: int = 0
    failed: int = 0
    failures: list[str] = field(default_factory=list)
    plan_ms: list[float] = field(default_factory=list)
    batch_ms: list[float] = field(default_factory=list)

    def fail(self, decisions: int, reason: str) -> None:
        self.failed += decisions
        if len(self.failures) < MAX_FAILURE_SAMPLES:
            self.failures.append(reason)
            log.warning("load generator: failed decision(s): %s", reason)


class _Broken(Exception):
    """The connection is unusable after a failure (already counted); open another."""


class LoadGenerator:
    """--clients keep-alive connections, each sending one request at a time until stopped."""

    def __init__(self, port: int | list[int], worlds: list[dict[str, Any]], args: argparse.Namespace) -> None:
        # Several ports (planner replicas): each connection goes to the next in turn.
        self.ports = [port] if isinstance(port, int) else list(port)
        self.port, self.hostport = self.ports[0], f"127.0.0.1:{self.ports[0]}"
        self._connections = 0
        self.worlds = worlds
        self.batch_share, self.batch_size, self.miss_share = args.batch_share, args.batch_size, args.miss_share
        self.timeout_s = args.timeout
        self._rng = random.Random(args.seed)
        self._fresh = 0
        self.stats = LoadStats()  # replaced by the caller at each phase boundary

    def _item(self) -> dict[str, Any]:
        world = dict(self._rng.choice(self.worlds))
        if self._rng.random() < self.miss_share:
            tag, self._fresh = f"m{self._fresh}", self._fresh + 1
        else:
            tag = f"h{self._rng.randrange(HIT_TAGS)}"
        # Neither the description nor the rule planner reads env_id, so the tag changes only the
        # cache key; the step is left out of the key, so a varied step still hits.
        world["env_id"] = f"{world['env_id']}#soak-{tag}"
        world["step"] = self._rng.randrange(world["max_steps"])
        return {"run_id": "soak-loadgen", "episode_id": f"lg-{tag}", "world": world}

    def _next(self) -> tuple[str, bytes, int]:
        if self._rng.random() < self.batch_share:
            items = [self._item() for _ in range(self.batch_size)]
            path, body = "/v1/plan/batch", {"requests": items}
        else:
            path, body, items = "/v1/plan", self._item(), [None]
        return path, post_request(path, json.dumps(body, separators=(",", ":")).encode(), self.hostport), len(items)

    async def client_loop(self, stop: asyncio.Event) -> None:
        """One connection's loop; a broken connection is counted and replaced."""
        while not stop.is_set():
            port = self.ports[self._connections % len(self.ports)]
            self._connections += 1
            try:
                async with Connection("127.0.0.1", port) as conn:
                    while not stop.is_set():
                        await self._one(conn)
            except _Broken:
                continue
            except OSError as exc:  # could not connect (or close): the planner is not there
                self.stats.fail(1, f"connect: {type(exc).__name__}: {exc}")
                await asyncio.sleep(0.5)

    async def _one(self, conn: Connection) -> None:
        path, request, n = self._next()
        stats = self.stats
        t0 = time.perf_counter()
        try:
            response = await asyncio.wait_for(conn.send(request), self.timeout_s)
        except TimeoutError:
            stats.fail(n, f"{path}: no answer within {self.timeout_s:g}s")
            raise _Broken from None
        except (OSError, asyncio.IncompleteReadError, LoadgenError, ValueError) as exc:
            stats.fail(n, f"{path}: {type(exc).__name__}: {exc}")
            raise _Broken from None
        ms = (time.perf_counter() - t0) * 1000.0
        if path == "/v1/plan":
            stats.plan_requests += 1
            stats.plan_ms.append(ms)
        else:
            stats.batch_requests += 1
            stats.batch_ms.append(ms)
        self._check(stats, path, response.status, response.body, n)

    @staticmethod
    def _check(stats: LoadStats, path: str, status: int, body: bytes, n: int) -> None:
        """Count the answer's decisions; anything but a well-formed answer is a failure."""
        if status != 200:
            try:
                error = PlanError.model_validate_json(body) if path == "/v1/plan" else None
            except ValidationError:
                error = None
            if error is not None and is_no_plan(error):
                stats.no_plan += 1
            else:
                stats.fail(n, f"{path}: HTTP {status}: {body[:200]!r}")
            return
        try:
            results: list[PlanResponse | PlanError] = (
                [PlanResponse.model_validate_json(body)] if path == "/v1/plan" else BatchPlanResponse.model_validate_json(body).responses
            )
        except ValidationError as exc:
            stats.fail(n, f"{path}: unparseable answer: {str(exc)[:200]}")
            return
        if len(results) != n:
            stats.fail(n, f"{path}: {len(results)} results for {n} requests")
            return
        for result in results:
            if isinstance(result, PlanResponse):
                stats.decisions += 1
                stats.cached += result.cached
            elif is_no_plan(result):
                stats.no_plan += 1
            else:
                stats.fail(1, f"{path}: error item: {result.error}: {result.detail}")


def make_worlds(env_ids: tuple[str, ...], seeds: int, seed: int) -> list[dict[str, Any]]:
    """Real WorldStates (full view): each env at reset and after a few random turns and moves
    (no pick-up or toggle, so no mission is spoiled)."""
    from lgrl_trainer.grounding.world import world_state
    from lgrl_trainer.rl.vec_env import make_env

    rng = random.Random(seed)
    worlds = []
    for env_id in env_ids:
        env = make_env(env_id)
        for s in range(seeds):
            env.reset(seed=seed * 1000 + s)
            for _ in range(rng.randrange(12)):
                env.step(rng.choice((0, 1, 2)))  # left, right, forward
            worlds.append(world_state(env, "full", env_id=env_id).model_dump(mode="json"))
        env.close()
    return worlds


async def prefill(port: int, worlds: list[dict[str, Any]], n: int, stats: LoadStats, *, batch: int = 256, connections: int = 2) -> None:
    """n decisions with keys never sent before, in batches (the planner's fastest path)."""
    hostport = f"127.0.0.1:{port}"
    starts = list(range(0, n, batch))

    async def sender() -> None:
        async with Connection("127.0.0.1", port) as conn:
            while starts:
                first = starts.pop()
                items = []
                for i in range(first, min(n, first + batch)):
                    world = {**worlds[i % len(worlds)], "env_id": f"{worlds[i % len(worlds)]['env_id']}#soak-p{i}"}
                    items.append({"run_id": "soak-loadgen", "episode_id": "lg-prefill", "world": world})
                body = json.dumps({"requests": items}, separators=(",", ":")).encode()
                response = await conn.send(post_request("/v1/plan/batch", body, hostport))
                LoadGenerator._check(stats, "/v1/plan/batch", response.status, response.body, len(items))

    t0 = time.monotonic()
    await asyncio.gather(*(sender() for _ in range(connections)))
    if n:
        log.info("prefill: %d decisions in %.0f s", n, time.monotonic() - t0)


async def plannable(port: int, worlds: list[dict[str, Any]]) -> tuple[list[dict[str, Any]], LoadStats]:
    """The worlds the rule planner has a plan for (one batch); the answers are counted too."""
    stats = LoadStats()
    body = json.dumps({"requests": [{"run_id": "soak-loadgen", "episode_id": "lg-check", "world": w} for w in worlds]}).encode()
    async with Connection("127.0.0.1", port) as conn:
        response = await conn.send(post_request("/v1/plan/batch", body, f"127.0.0.1:{port}"))
    LoadGenerator._check(stats, "/v1/plan/batch", response.status, response.body, len(worlds))
    if stats.failed:
        raise RuntimeError(f"the planner failed on the load generator's worlds: {stats.failures[:3]}")
    answers = BatchPlanResponse.model_validate_json(response.body).responses
    return [w for w, a in zip(worlds, answers) if isinstance(a, PlanResponse)], stats


@dataclass
class WorkerTotals:
    updates: int = 0
    requests: int = 0
    errors: int = 0
    no_plan: int = 0


class TrainerWorker:
    """One `lgrl-trainer train` subprocess; its figures come from its log.csv and its log."""

    def __init__(self, index: int, planner_url: str, run_dir: Path, args: argparse.Namespace) -> None:
        self.index, self.run_dir = index, run_dir
        self.log_path = run_dir.with_suffix(".log")
        self.cmd = [
            console_script("lgrl-trainer"), "train", "--method", "lgrl", "--env", args.env, "--planner-url", planner_url,
            "--run-dir", str(run_dir), "--frames", str(10**9), "--num-envs", str(args.num_envs), "--rollout-len", str(args.rollout_len),
            "--no-concurrent", "--threads", "1", "--no-tensorboard", "--save-every", "1000000", "--seed", str(args.seed + index),
        ]  # fmt: skip  (frames: far more than any window; the run ends by SIGTERM)
        self.proc: subprocess.Popen | None = None
        self.exit_code: int | None = None
        self.alive_until_stop = False

    def start(self) -> None:
        self.run_dir.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "ab") as out:
            self.proc = subprocess.Popen(self.cmd, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)

    def exited(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def totals(self) -> WorkerTotals:
        """Sums over the complete rows of log.csv so far (a row being written is left out)."""
        path = self.run_dir / "log.csv"
        totals = WorkerTotals()
        for row in read_rows(path) if path.exists() else []:
            totals.updates += 1
            totals.requests += int(row["planner/requests"])
            totals.errors += int(row["planner/errors"])
            totals.no_plan += int(row.get("planner/no_plan") or 0)
        return totals

    def outage_retries(self) -> int:
        """Attempts HttpPlanner retried (transport errors, timeouts, 5xx): each logs one warning."""
        if not self.log_path.exists():
            return 0
        return sum(OUTAGE_MARK in line for line in self.log_path.read_text(errors="replace").splitlines())

    def signal_stop(self) -> None:
        """SIGTERM: train.py finishes its update, saves a checkpoint and exits 143."""
        assert self.proc is not None
        self.alive_until_stop = self.proc.poll() is None
        if self.alive_until_stop:
            self.proc.send_signal(signal.SIGTERM)

    def wait_stopped(self, grace_s: float) -> None:
        """Wait for the exit after signal_stop(); SIGKILL (and no exit code) past grace_s."""
        assert self.proc is not None
        try:
            self.exit_code = self.proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            log.error("trainer %d did not stop within %.0f s of SIGTERM; killing it (see %s)", self.index, grace_s, self.log_path)
            self.proc.kill()
            self.proc.wait()
            self.exit_code = None

    @property
    def clean_exit(self) -> bool:
        return self.alive_until_stop and self.exit_code in (0, SIGTERM_EXIT)

    def tail(self, lines: int = 15) -> str:
        text = self.log_path.read_text(errors="replace") if self.log_path.exists() else ""
        return "\n".join(text.splitlines()[-lines:])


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
