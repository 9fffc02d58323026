"""Benchmark of the planner service on loopback: decisions/s through /v1/plan/batch (rule
backend, cache misses then hits) and /v1/plan latency at N concurrent clients.

It starts `lgrl-planner serve` in a subprocess on a free port with a temporary data dir, drives
it from this process, prints the figures (and writes them as JSON with --json), and stops it.
Requests are real WorldStates recorded from Minigrid envs (tests/fixtures/worlds.json). The
cache key leaves out the step counters (an agent back in the same situation hits), so to make
every request of a miss pass a distinct key, its env_id carries a tag ("...#b17") that neither
the description nor the rule planner reads: a miss costs exactly a real decision. The hit pass
sends the same bodies again.

The client shares the machine's cores with the planner, so its cost is measured and printed:
CPU milliseconds per request of this process and of the planner's processes, per pass. The
default client (lgrl_planner.loadgen) writes pre-built request bytes on keep-alive connections;
`--client httpx` drives the same load through httpx, to show what a heavier client costs.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Awaitable, Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx

from lgrl_planner.loadgen import Connection, get_request, post_request

log = logging.getLogger(__name__)

DEFAULT_WORLDS = Path(__file__).resolve().parents[3] / "tests" / "fixtures" / "worlds.json"
CLIENTS = ("raw", "httpx")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--worlds", type=Path, default=DEFAULT_WORLDS, help="JSON fixture of recorded WorldStates")
    p.add_argument("--decisions", type=int, default=8192, help="decisions per batch pass (default 8192)")
    p.add_argument("--batch-size", type=int, default=256, help="requests per /v1/plan/batch call (default 256)")
    p.add_argument("--batch-clients", type=int, default=2, help="concurrent batch callers (default 2)")
    p.add_argument("--clients", type=int, default=32, help="concurrent /v1/plan clients (default 32)")
    p.add_argument("--requests", type=int, default=3200, help="/v1/plan requests per latency pass (default 3200)")
    p.add_argument("--backend", default="rule", help="planner backend (default rule)")
    p.add_argument("--workers", type=int, default=1, help="uvicorn worker processes of the planner (default 1)")
    p.add_argument("--client", choices=CLIENTS, default="raw", help="raw: lgrl_planner.loadgen (default); httpx: httpx.AsyncClient")
    p.add_argument("--url", default=None, help="measure this running planner instead of starting one (its cache must be empty)")
    p.add_argument("--json", type=Path, default=None, help="also write the figures here")
    p.add_argument("--log-level", default="WARNING", help="log level of this command and of the planner it starts")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def planner_process(
    data_dir: Path, *, port: int, backend: str = "rule", log_level: str = "WARNING", extra: list[str] | None = None
) -> Iterator[tuple[str, int]]:
    """A `lgrl-planner serve` subprocess on 127.0.0.1:port; yields (base URL, pid) once /healthz answers."""
    cmd = [sys.executable, "-m", "lgrl_planner.cli", "serve", "--host", "127.0.0.1", "--port", str(port),
           "--backend", backend, "--data-dir", str(data_dir), "--log-level", log_level, *(extra or [])]  # fmt: skip
    proc = subprocess.Popen(cmd)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_until_up(url, proc)
        yield url, proc.pid
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def wait_until_up(url: str, proc: subprocess.Popen | None = None, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"the planner exited with status {proc.returncode} before it was up")
        try:
            if httpx.get(url + "/readyz", timeout=1.0).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.05)
    raise RuntimeError(f"the planner at {url} did not come up within {timeout_s:g}s")


def process_tree_cpu_s(root: int | None) -> float | None:
    """User + system CPU seconds of `root` and its live descendants (uvicorn's workers), from
    /proc; None without a root or a /proc."""
    if root is None or not Path("/proc").is_dir():
        return None
    tick = os.sysconf("SC_CLK_TCK")
    stats: dict[int, tuple[int, float]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # the process ended meanwhile
        stats[int(entry.name)] = (int(fields[1]), (int(fields[11]) + int(fields[12])) / tick)
    tree, grew = {root}, True
    while grew:
        grew = False
        for pid, (ppid, _) in stats.items():
            if ppid in tree and pid not in tree:
                tree.add(pid)
                grew = True
    return sum(stats[pid][1] for pid in tree if pid in stats)


def tagged_bodies(worlds: list[dict[str, Any]], n: int, *, offset: int = 0) -> list[dict[str, Any]]:
    """n PlanRequests with n distinct cache keys: world i % len(worlds), env_id tagged with i."""
    out = []
    for i in range(offset, offset + n):
        world = dict(worlds[i % len(worlds)])
        world["env_id"] = f"{world['env_id']}#b{i}"
        world["step"] = (i // len(worlds)) % world["max_steps"]
        out.append({"run_id": "bench", "episode_id": f"ep-{i % len(worlds)}", "world": world})
    return out


# A "poster" sends one POST body to a path and returns the response body; one per connection.
Poster = Callable[[str, bytes], Awaitable[bytes]]


class _Clients:
    """Opens connections of the chosen client kind: each yields a Poster."""

    def __init__(self, url: str, kind: str) -> None:
        parts = urlsplit(url)
        self.url, self.kind = url, kind
        self.host, self.port = parts.hostname or "127.0.0.1", parts.port or 80
        self.hostport = f"{self.host}:{self.port}"

    async def open(self, stack: contextlib.AsyncExitStack) -> Poster:
        if self.kind == "httpx":
            # One client (one keep-alive connection) per caller, as separate trainers would have.
            client = await stack.enter_async_context(httpx.AsyncClient(base_url=self.url, timeout=60.0))
            await client.get("/healthz")

            async def post_httpx(path: str, body: bytes) -> bytes:
                r = await client.post(path, content=body, headers={"Content-Type": "application/json"})
                r.raise_for_status()
                return r.content

            return post_httpx
        conn = await stack.enter_async_context(Connection(self.host, self.port))
        await conn.check(get_request("/healthz", self.hostport))

        async def post_raw(path: str, body: bytes) -> bytes:
            return (await conn.check(post_request(path, body, self.hostport))).body

        return post_raw


@dataclass
class Pass:
    """One measured pass: wall seconds, CPU seconds of the client and of the server, and answers."""

    wall_s: float
    client_cpu_s: float
    server_cpu_s: float | None  # None when the planner is not a process this command started
    requests: int
    decisions: int
    cached: int
    latencies_ms: list[float]

    def figures(self, prefix: str) -> dict[str, Any]:
        out = {
            f"{prefix}_decisions_per_s": self.decisions / self.wall_s,
            f"{prefix}_cached": self.cached,
            f"{prefix}_client_cpu_ms_per_request": 1000.0 * self.client_cpu_s / self.requests,
            f"{prefix}_client_cores": self.client_cpu_s / self.wall_s,
        }
        if self.server_cpu_s is not None:
            out[f"{prefix}_server_cpu_ms_per_decision"] = 1000.0 * self.server_cpu_s / max(self.decisions, 1)
            out[f"{prefix}_server_cores"] = self.server_cpu_s / self.wall_s
        if self.latencies_ms:
            out[f"{prefix}_p50_ms"] = statistics.median(self.latencies_ms)
            out[f"{prefix}_p99_ms"] = percentile(self.latencies_ms, 0.99)
        return out


async def run_pass(clients: _Clients, server_pid: int | None, path: str, bodies: list[bytes], concurrency: int) -> Pass:
    """Send every body to `path`, `concurrency` connections at a time, each request timed."""
    queue = list(reversed(bodies))
    latencies: list[float] = []
    decisions = cached = 0

    async def worker(post: Poster) -> None:
        nonlocal decisions, cached
        await ready.wait()
        while queue:
            body = queue.pop()
            t0 = time.perf_counter()
            data = await post(path, body)
            latencies.append((time.perf_counter() - t0) * 1000.0)
            # counted on the bytes: parsing every answer would bill the client for JSON
            decisions += data.count(b'"subgoal":{')
            cached += data.count(b'"cached":true')

    ready = asyncio.Event()
    async with contextlib.AsyncExitStack() as stack:
        posters = [await clients.open(stack) for _ in range(concurrency)]  # connect before the clock starts
        tasks = [asyncio.create_task(worker(p)) for p in posters]
        await asyncio.sleep(0.2)
        cpu0, server0, t0 = time.process_time(), process_tree_cpu_s(server_pid), time.perf_counter()
        ready.set()
        await asyncio.gather(*tasks)
        wall = time.perf_counter() - t0
        cpu, server1 = time.process_time() - cpu0, process_tree_cpu_s(server_pid)
        server = None if server0 is None or server1 is None else server1 - server0
    return Pass(wall, cpu, server, len(bodies), decisions, cached, latencies)


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def _encode(value: Any) -> bytes:
    return json.dumps(value, separators=(",", ":")).encode()


async def measure(url: str, server_pid: int | None, worlds: list[dict[str, Any]], args: argparse.Namespace) -> dict[str, Any]:
    clients = _Clients(url, args.client)
    items = tagged_bodies(worlds, args.decisions)
    batches = [_encode({"requests": items[i : i + args.batch_size]}) for i in range(0, len(items), args.batch_size)]
    singles = [_encode(b) for b in tagged_bodies(worlds, args.requests, offset=args.decisions)]
    figures: dict[str, Any] = {
        "backend": args.backend,
        "workers": args.workers,
        "client": args.client,
        "cpus": os.cpu_count(),
        "batch_size": args.batch_size,
        "batch_decisions": args.decisions,
        "batch_clients": args.batch_clients,
        "plan_clients": args.clients,
        "plan_requests": args.requests,
    }
    for prefix, path, bodies, concurrency in (
        ("batch_miss", "/v1/plan/batch", batches, args.batch_clients),
        ("batch_hit", "/v1/plan/batch", batches, args.batch_clients),
        ("plan_miss", "/v1/plan", singles, args.clients),
        ("plan_hit", "/v1/plan", singles, args.clients),
    ):
        figures.update((await run_pass(clients, server_pid, path, bodies, concurrency)).figures(prefix))
    async with httpx.AsyncClient(base_url=url) as client:
        stats = (await client.get("/v1/cache/stats")).json()
    figures["cache_hits"], figures["cache_misses"] = stats["hits"], stats["misses"]
    return figures


def report(figures: dict[str, Any]) -> str:
    f = figures
    workers = "one uvicorn worker" if f["workers"] == 1 else f"{f['workers']} uvicorn workers"

    def cost(prefix: str) -> str:
        client = f"client {f[prefix + '_client_cpu_ms_per_request']:.3f} ms CPU/request ({f[prefix + '_client_cores']:.2f} cores)"
        if prefix + "_server_cpu_ms_per_decision" not in f:
            return client + ", planner CPU not measured"
        return client + f", planner {f[prefix + '_server_cpu_ms_per_decision']:.3f} ms CPU/decision ({f[prefix + '_server_cores']:.2f} cores)"

    return "\n".join(
        [
            f"planner bench (backend {f['backend']}, loopback, {workers}, {f['client']} client, {f['cpus']} CPUs)",
            f"  /v1/plan/batch, {f['batch_decisions']} decisions in batches of {f['batch_size']}, {f['batch_clients']} callers:",
            f"    cache misses: {f['batch_miss_decisions_per_s']:8.0f} decisions/s   {cost('batch_miss')}",
            f"    cache hits:   {f['batch_hit_decisions_per_s']:8.0f} decisions/s   {cost('batch_hit')}   (target >= 2000)",
            f"  /v1/plan, {f['plan_clients']} concurrent clients, {f['plan_requests']} requests per pass:",
            (
                f"    cache misses: p50 {f['plan_miss_p50_ms']:6.1f} ms   p99 {f['plan_miss_p99_ms']:6.1f} ms   "
                f"{f['plan_miss_decisions_per_s']:6.0f}/s   {cost('plan_miss')}"
            ),
            (
                f"    cache hits:   p50 {f['plan_hit_p50_ms']:6.1f} ms   p99 {f['plan_hit_p99_ms']:6.1f} ms   "
                f"{f['plan_hit_decisions_per_s']:6.0f}/s   {cost('plan_hit')}   (target p99 < 50 ms)"
            ),
            (
                f"  answers marked cached: batch {f['batch_miss_cached']} then {f['batch_hit_cached']}, "
                f"plan {f['plan_miss_cached']} then {f['plan_hit_cached']}; cache stats of the serving worker: "
                f"{f['cache_hits']} hits, {f['cache_misses']} misses"
            ),
        ]
    )


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    worlds = json.loads(args.worlds.read_text())["worlds"]
    if args.url is not None:
        figures = asyncio.run(measure(args.url.rstrip("/"), None, worlds, args))
    else:
        with tempfile.TemporaryDirectory(prefix="lgrl-planner-bench-") as tmp:
            extra = ["--workers", str(args.workers)] if args.workers != 1 else []
            with planner_process(Path(tmp), port=free_port(), backend=args.backend, log_level=args.log_level, extra=extra) as (url, pid):
                figures = asyncio.run(measure(url, pid, worlds, args))
    print(report(figures))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(figures, indent=2) + "\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m lgrl_planner.bench", description=__doc__.split("\n")[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
