"""Benchmark of the planner service on loopback: decisions/s through /v1/plan/batch (rule
backend, cache misses then hits) and /v1/plan latency at N concurrent clients.

It starts `lgrl-planner serve` in a subprocess on a free port with a temporary data dir, drives
it with asyncio + httpx from this process, prints the figures (and writes them as JSON with
--json), and stops it. Requests are real WorldStates recorded from Minigrid envs
(tests/fixtures/worlds.json); each distinct (world, step) is a distinct cache key, so the first
pass misses and the second pass of the same bodies hits.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import httpx

log = logging.getLogger(__name__)

DEFAULT_WORLDS = Path(__file__).resolve().parents[3] / "tests" / "fixtures" / "worlds.json"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--worlds", type=Path, default=DEFAULT_WORLDS, help="JSON fixture of recorded WorldStates")
    p.add_argument("--decisions", type=int, default=8192, help="decisions per batch pass (default 8192)")
    p.add_argument("--batch-size", type=int, default=256, help="requests per /v1/plan/batch call (default 256)")
    p.add_argument("--batch-clients", type=int, default=2, help="concurrent batch callers (default 2)")
    p.add_argument("--clients", type=int, default=32, help="concurrent /v1/plan clients (default 32)")
    p.add_argument("--requests", type=int, default=3200, help="/v1/plan requests per latency pass (default 3200)")
    p.add_argument("--backend", default="rule", help="planner backend (default rule)")
    p.add_argument("--json", type=Path, default=None, help="also write the figures here")
    p.add_argument("--log-level", default="WARNING", help="log level of this command and of the planner it starts")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def planner_process(data_dir: Path, *, port: int, backend: str = "rule", log_level: str = "WARNING", extra: list[str] | None = None) -> Iterator[str]:
    """A `lgrl-planner serve` subprocess on 127.0.0.1:port; yields its base URL once /healthz answers."""
    cmd = [sys.executable, "-m", "lgrl_planner.cli", "serve", "--host", "127.0.0.1", "--port", str(port),
           "--backend", backend, "--data-dir", str(data_dir), "--log-level", log_level, *(extra or [])]  # fmt: skip
    proc = subprocess.Popen(cmd)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_until_up(url, proc)
        yield url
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
            if httpx.get(url + "/healthz", timeout=1.0).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.05)
    raise RuntimeError(f"the planner at {url} did not come up within {timeout_s:g}s")


def request_bodies(worlds: list[dict[str, Any]], n: int, *, offset: int = 0) -> list[dict[str, Any]]:
    """n distinct PlanRequests: world i % len(worlds) at a step that makes each key unique."""
    out = []
    for i in range(offset, offset + n):
        world = dict(worlds[i % len(worlds)])
        world["step"] = (i // len(worlds)) % world["max_steps"]
        out.append({"run_id": "bench", "episode_id": f"ep-{i % len(worlds)}", "world": world})
    return out


async def batch_pass(url: str, bodies: list[bytes], clients: int) -> tuple[float, int]:
    """(seconds, answered) to send every batch body, `clients` at a time."""
    queue = list(bodies)
    answered = 0

    async def worker(client: httpx.AsyncClient) -> None:
        nonlocal answered
        while queue:
            body = queue.pop()
            r = await client.post("/v1/plan/batch", content=body, headers={"Content-Type": "application/json"})
            r.raise_for_status()
            answered += sum(1 for x in r.json()["responses"] if "subgoal" in x)

    async with httpx.AsyncClient(base_url=url, timeout=60.0) as client:
        t0 = time.perf_counter()
        await asyncio.gather(*(worker(client) for _ in range(clients)))
        return time.perf_counter() - t0, answered


async def latency_pass(url: str, bodies: list[bytes], clients: int) -> list[float]:
    """Latency in ms of each /v1/plan call, `clients` concurrent callers."""
    queue = list(bodies)
    latencies: list[float] = []

    async def worker() -> None:
        # One client (one keep-alive connection) per caller, as separate trainers would have:
        # a shared pool's bookkeeping would be measured instead of the planner.
        async with httpx.AsyncClient(base_url=url, timeout=60.0) as client:
            await client.get("/healthz")  # connect before the clock starts
            await ready.wait()
            while queue:
                body = queue.pop()
                t0 = time.perf_counter()
                r = await client.post("/v1/plan", content=body, headers={"Content-Type": "application/json"})
                latencies.append((time.perf_counter() - t0) * 1000.0)
                r.raise_for_status()

    ready = asyncio.Event()
    tasks = [asyncio.create_task(worker()) for _ in range(clients)]
    await asyncio.sleep(0.5)
    ready.set()
    await asyncio.gather(*tasks)
    return latencies


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(q * (len(ordered) - 1))))]


async def measure(url: str, worlds: list[dict[str, Any]], args: argparse.Namespace) -> dict[str, Any]:
    items = request_bodies(worlds, args.decisions)
    batches = [
        json.dumps({"requests": items[i : i + args.batch_size]}, separators=(",", ":")).encode()
        for i in range(0, len(items), args.batch_size)
    ]
    miss_s, miss_n = await batch_pass(url, batches, args.batch_clients)
    hit_s, hit_n = await batch_pass(url, batches, args.batch_clients)

    singles = [json.dumps(b, separators=(",", ":")).encode() for b in request_bodies(worlds, args.requests, offset=args.decisions)]
    miss_lat = await latency_pass(url, singles, args.clients)
    hit_lat = await latency_pass(url, singles, args.clients)
    async with httpx.AsyncClient(base_url=url) as client:
        stats = (await client.get("/v1/cache/stats")).json()
    return {
        "backend": args.backend,
        "batch_size": args.batch_size,
        "batch_decisions": args.decisions,
        "batch_miss_decisions_per_s": miss_n / miss_s,
        "batch_hit_decisions_per_s": hit_n / hit_s,
        "plan_clients": args.clients,
        "plan_requests": args.requests,
        "plan_miss_p50_ms": statistics.median(miss_lat),
        "plan_miss_p99_ms": percentile(miss_lat, 0.99),
        "plan_hit_p50_ms": statistics.median(hit_lat),
        "plan_hit_p99_ms": percentile(hit_lat, 0.99),
        "cache_hits": stats["hits"],
        "cache_misses": stats["misses"],
    }


def report(figures: dict[str, Any]) -> str:
    f = figures
    return "\n".join(
        [
            f"planner bench (backend {f['backend']}, loopback, one uvicorn worker)",
            f"  /v1/plan/batch, {f['batch_decisions']} decisions in batches of {f['batch_size']}:",
            f"    cache misses: {f['batch_miss_decisions_per_s']:8.0f} decisions/s",
            f"    cache hits:   {f['batch_hit_decisions_per_s']:8.0f} decisions/s   (target >= 2000)",
            f"  /v1/plan, {f['plan_clients']} concurrent clients, {f['plan_requests']} requests per pass:",
            f"    cache misses: p50 {f['plan_miss_p50_ms']:6.1f} ms   p99 {f['plan_miss_p99_ms']:6.1f} ms",
            f"    cache hits:   p50 {f['plan_hit_p50_ms']:6.1f} ms   p99 {f['plan_hit_p99_ms']:6.1f} ms   (target p99 < 50 ms)",
            f"  cache: {f['cache_hits']} hits, {f['cache_misses']} misses",
        ]
    )


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    worlds = json.loads(args.worlds.read_text())["worlds"]
    with tempfile.TemporaryDirectory(prefix="lgrl-planner-bench-") as tmp:
        with planner_process(Path(tmp), port=free_port(), backend=args.backend, log_level=args.log_level) as url:
            figures = asyncio.run(measure(url, worlds, args))
    print(report(figures))
    if args.json is not None:
        args.json.write_text(json.dumps(figures, indent=2))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m lgrl_planner.bench", description=__doc__.split("\n")[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
