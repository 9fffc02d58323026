"""`lgrl-trainer latency-proxy`: a forwarding HTTP proxy that delays every request, to stand a
planner on loopback in for one on another host (+50 ms) or behind an LLM cache miss (+300 ms).

    lgrl-trainer latency-proxy --upstream http://127.0.0.1:8000 --delay-ms 300 --port 8300

Each request is held `delay_ms` before it is forwarded (to the same path, with its body and
headers), then the upstream's answer goes back as it came. Requests are delayed concurrently,
as a far link delays them: eight requests in flight each arrive `delay_ms` late, not eight
times that. HTTP/1.1 with keep-alive and Content-Length bodies, which is what the trainer's
httpx client sends; nothing else (no chunked uploads, no TLS). `LatencyProxy` runs it as a
child process on a free loopback port for the bench, the tests and scripts/latency_learning.sh.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from types import TracebackType

import httpx

from lgrl_shared.processes import stop_process
from lgrl_trainer.planning.planner_process import free_port

log = logging.getLogger(__name__)

HOP_HEADERS = {"connection", "keep-alive", "transfer-encoding", "host", "content-length", "proxy-connection"}
MAX_HEAD = 64 * 1024


class _BadRequest(Exception):
    pass


async def _read_request(reader: asyncio.StreamReader) -> tuple[str, str, list[tuple[str, str]], bytes] | None:
    """(method, target, headers, body) of the next request on the connection; None at its end."""
    try:
        head = await reader.readuntil(b"\r\n\r\n")
    except asyncio.IncompleteReadError:
        return None
    except asyncio.LimitOverrunError as exc:
        raise _BadRequest(f"request head over {MAX_HEAD} bytes") from exc
    lines = head.decode("latin-1").split("\r\n")
    try:
        method, target, _ = lines[0].split(" ", 2)
    except ValueError as exc:
        raise _BadRequest(f"bad request line {lines[0]!r}") from exc
    headers = [tuple(part.strip() for part in line.split(":", 1)) for line in lines[1:] if ":" in line]
    length = next((int(v) for k, v in headers if k.lower() == "content-length"), 0)
    body = await reader.readexactly(length) if length else b""
    return method, target, headers, body


def _response_bytes(status: int, reason: str, headers: list[tuple[str, str]], body: bytes) -> bytes:
    lines = [f"HTTP/1.1 {status} {reason}"]
    lines += [f"{k}: {v}" for k, v in headers if k.lower() not in HOP_HEADERS]
    lines += [f"Content-Length: {len(body)}", "Connection: keep-alive", "", ""]
    return "\r\n".join(lines).encode("latin-1") + body


class _Proxy:
    def __init__(self, upstream: str, delay_ms: float) -> None:
        self.delay_s = delay_ms / 1000.0
        self.client = httpx.AsyncClient(base_url=upstream.rstrip("/"), timeout=None,
                                        limits=httpx.Limits(max_connections=None, max_keepalive_connections=64))

    async def handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while (request := await _read_request(reader)) is not None:
                writer.write(await self._forward(*request))
                await writer.drain()
        except _BadRequest as exc:
            writer.write(_response_bytes(400, "Bad Request", [("Content-Type", "text/plain")], str(exc).encode()))
        except (ConnectionError, asyncio.IncompleteReadError):
            pass  # the client went away
        finally:
            writer.close()

    async def _forward(self, method: str, target: str, headers: list[tuple[str, str]], body: bytes) -> bytes:
        await asyncio.sleep(self.delay_s)  # the far link, before the planner sees the request
        sent = [(k, v) for k, v in headers if k.lower() not in HOP_HEADERS]
        try:
            resp = await self.client.request(method, target, headers=sent, content=body)
        except httpx.HTTPError as exc:  # the planner is down: say so as a gateway would
            return _response_bytes(502, "Bad Gateway", [("Content-Type", "text/plain")],
                                   f"latency proxy: upstream unreachable: {type(exc).__name__}: {exc}".encode())
        return _response_bytes(resp.status_code, resp.reason_phrase, list(resp.headers.items()), resp.content)


async def serve(upstream: str, delay_ms: float, host: str, port: int) -> None:
    proxy = _Proxy(upstream, delay_ms)
    server = await asyncio.start_server(proxy.handle, host, port, limit=MAX_HEAD)
    log.info("latency proxy on http://%s:%d -> %s, +%.0f ms per request", host, port, upstream, delay_ms)
    async with server:
        await server.serve_forever()


class LatencyProxy:
    """`with LatencyProxy(upstream, delay_ms) as proxy: ... proxy.url ...`: the proxy as a child process."""

    def __init__(self, upstream: str, delay_ms: float, log_path: Path | None = None, ready_timeout_s: float = 30.0) -> None:
        self.upstream, self.delay_ms = upstream, delay_ms
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log_path = log_path
        self.ready_timeout_s = ready_timeout_s
        self.proc: subprocess.Popen | None = None

    def start(self) -> LatencyProxy:
        cmd = [sys.executable, "-m", "lgrl_trainer.cli", "--log-level", "WARNING", "latency-proxy",
               "--upstream", self.upstream, "--delay-ms", str(self.delay_ms), "--port", str(self.port)]
        out = open(self.log_path, "ab") if self.log_path else subprocess.DEVNULL
        try:
            self.proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        finally:
            if self.log_path:
                out.close()
        deadline = time.monotonic() + self.ready_timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"the latency proxy exited with code {self.proc.returncode}; see {self.log_path}")
            try:
                with urllib.request.urlopen(f"{self.url}/healthz", timeout=5 + self.delay_ms / 1000):
                    return self
            except OSError:
                time.sleep(0.1)
        self.stop()
        raise RuntimeError(f"the latency proxy at {self.url} (to {self.upstream}) did not answer within {self.ready_timeout_s:.0f} s")

    def stop(self) -> None:
        if self.proc is not None:
            stop_process(self.proc, grace_s=5.0)

    def __enter__(self) -> LatencyProxy:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.stop()


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--upstream", required=True, help="the planner's URL, e.g. http://127.0.0.1:8000")
    p.add_argument("--delay-ms", type=float, required=True, help="added to every request before it is forwarded")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, required=True)


def run(args: argparse.Namespace) -> int:
    if args.delay_ms < 0:
        print("lgrl-trainer latency-proxy: --delay-ms must be >= 0", file=sys.stderr)
        return 2
    try:
        asyncio.run(serve(args.upstream, args.delay_ms, args.host, args.port))
    except KeyboardInterrupt:
        pass
    return 0
