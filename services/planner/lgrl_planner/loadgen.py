"""A minimal keep-alive HTTP/1.1 client for the benchmark: pre-built request bytes over one
asyncio stream, responses read by Content-Length.

Why not httpx: on this 2-core machine the benchmark client shares the CPUs with the planner,
and httpx's per-request machinery (request and response models, header normalisation, the
connection pool's locks) costs several times what the planner spends on a cache hit, so the
figures would measure the client. This client does only what a benchmark of our own server
needs: it speaks to uvicorn, which always answers with a Content-Length, over loopback.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass
from typing import Self


class LoadgenError(RuntimeError):
    """The server answered something this client cannot read, or an error status."""


@dataclass(frozen=True)
class RawResponse:
    status: int
    body: bytes


def post_request(path: str, body: bytes, host: str) -> bytes:
    """The bytes of one POST with a JSON body, ready to be written as they are."""
    head = (
        f"POST {path} HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\n"
        f"Content-Length: {len(body)}\r\n\r\n"
    )
    return head.encode("ascii") + body


def get_request(path: str, host: str) -> bytes:
    return f"GET {path} HTTP/1.1\r\nHost: {host}\r\n\r\n".encode("ascii")


class Connection:
    """One keep-alive connection; one request at a time (HTTP/1.1 without pipelining)."""

    def __init__(self, host: str, port: int) -> None:
        self.host = host
        self.port = port
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None

    async def __aenter__(self) -> Self:
        self._reader, self._writer = await asyncio.open_connection(self.host, self.port)
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self._writer is not None:
            self._writer.close()
            await self._writer.wait_closed()

    async def send(self, request: bytes) -> RawResponse:
        """Write a request built by post_request/get_request and read its response."""
        assert self._reader is not None and self._writer is not None, "use `async with Connection(...)`"
        self._writer.write(request)
        head = await self._reader.readuntil(b"\r\n\r\n")
        lines = head.split(b"\r\n")
        try:
            status = int(lines[0].split(b" ", 2)[1])
        except (IndexError, ValueError) as exc:
            raise LoadgenError(f"not an HTTP status line: {lines[0][:80]!r}") from exc
        length = None
        for line in lines[1:]:
            name, _, value = line.partition(b":")
            if name.strip().lower() == b"content-length":
                length = int(value.strip())
                break
        if length is None:
            raise LoadgenError("the response has no Content-Length; this client reads only such responses")
        body = await self._reader.readexactly(length)
        return RawResponse(status, body)

    async def check(self, request: bytes) -> RawResponse:
        """send(), and LoadgenError on any status but 200."""
        response = await self.send(request)
        if response.status != 200:
            raise LoadgenError(f"HTTP {response.status}: {response.body[:200]!r}")
        return response
