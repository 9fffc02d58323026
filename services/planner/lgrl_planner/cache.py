"""The answer cache (diskcache under the data dir), its key, and single-flight.

Key: sha256 of the canonical JSON (sorted keys, compact separators) of everything that can
change an answer: the backend identity from the chain (backend, model, decoding parameters,
prompt version), and every input of the prompt (mission, observability, rendered description,
whole history), followed by the world state's own canonical JSON without its step counters,
since the rule backend plans on the world and not only on its description. `step` and
`max_steps` enter no prompt and no plan, so leaving them out lets an agent that comes back to
the same situation later in an episode (or in another episode) hit.

Single-flight: identical requests in flight at once make one backend call. Within a process
the first caller owns an asyncio future that the others await. Across `--workers` processes
the owner also takes a lease in the shared diskcache (an atomic `add`), and callers in other
processes poll for the answer until the lease is released or their deadline passes.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import os
import time
import uuid
from collections.abc import Awaitable, Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import diskcache
from pydantic import BaseModel

from lgrl_shared.schemas import Subgoal, WorldState

log = logging.getLogger(__name__)

_ANSWER = "a:"
_LEASE = "l:"


def canonical_json(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False)


def world_json(world: WorldState) -> str:
    """Canonical JSON text of a WorldState: pydantic writes a model's fields in their declared
    order whatever the order of the keys it was parsed from, so equal worlds give equal text."""
    return world.model_dump_json()


_NOT_PLANNED_ON = {"step", "max_steps"}


def cache_key(
    identity: Mapping[str, Any],
    world: WorldState,
    description: str,
    history: Sequence[Subgoal],
) -> str:
    """The cache key of one decision; equal inputs give equal keys whatever their key order.

    sha256 over the canonical JSON of identity and prompt inputs, then a newline, then the
    world's canonical JSON less its step counters.
    """
    payload = {
        "identity": dict(identity),
        "mission": world.mission,
        "observability": world.observability,
        "description": description,
        "history": [h.model_dump(mode="json") for h in history],
    }
    digest = hashlib.sha256(canonical_json(payload).encode())
    digest.update(b"\n")
    digest.update(world.model_dump_json(exclude=_NOT_PLANNED_ON).encode())
    return digest.hexdigest()


@dataclass(frozen=True)
class CachedAnswer:
    """What a hit gives back: enough to answer and to point at the decision it came from."""

    subgoal: dict[str, Any]
    plan: list[dict[str, Any]]
    backend: str
    model: str | None
    trace_id: str

    def to_dict(self) -> dict[str, Any]:
        return {"subgoal": self.subgoal, "plan": self.plan, "backend": self.backend, "model": self.model, "trace_id": self.trace_id}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> CachedAnswer:
        return cls(data["subgoal"], data["plan"], data["backend"], data.get("model"), data["trace_id"])


class CacheStats(BaseModel):
    hits: int
    misses: int
    count: int
    size_bytes: int
    directory: str
    ttl_s: float | None
    size_limit_bytes: int
    singleflight_waits: int


class SingleFlightTimeout(TimeoutError):
    """Another process held the decision past this request's deadline."""


class AnswerCache:
    def __init__(self, directory: Path, *, ttl_s: float | None, size_limit_bytes: int, lease_s: float, poll_s: float) -> None:
        self.directory = directory
        self.ttl_s = ttl_s
        self.size_limit_bytes = size_limit_bytes
        self.lease_s = lease_s
        self.poll_s = poll_s
        directory.mkdir(parents=True, exist_ok=True)
        self._cache = diskcache.Cache(str(directory), size_limit=size_limit_bytes, eviction_policy="least-recently-stored")
        self._inflight: dict[str, asyncio.Future[CachedAnswer | None]] = {}
        self._owner = f"{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self.hits = 0
        self.misses = 0
        self.singleflight_waits = 0

    def get(self, key: str) -> CachedAnswer | None:
        data = self._cache.get(_ANSWER + key)
        if data is None:
            self.misses += 1
            return None
        self.hits += 1
        return CachedAnswer.from_dict(data)

    def put(self, key: str, answer: CachedAnswer) -> None:
        self._cache.set(_ANSWER + key, answer.to_dict(), expire=self.ttl_s)

    async def single_flight(
        self,
        key: str,
        compute: Callable[[], Awaitable[CachedAnswer | None]],
        *,
        deadline: float,
    ) -> tuple[CachedAnswer | None, bool]:
        """(answer, shared): compute once per key across callers and processes.

        `compute` returns the answer to share, or None when it has none worth caching (its
        caller then answers from its own result). `shared` is True when this caller reused
        another's answer. `deadline` is a time.monotonic() value.
        """
        pending = self._inflight.get(key)
        if pending is not None:
            self.singleflight_waits += 1
            answer = await asyncio.shield(pending)
            if answer is not None:
                return answer, True
            # the owner had nothing cacheable: this caller computes its own.
            return await compute(), False
        future: asyncio.Future[CachedAnswer | None] = asyncio.get_running_loop().create_future()
        self._inflight[key] = future
        try:
            answer, shared = await self._across_processes(key, compute, deadline)
            future.set_result(answer)
            return answer, shared
        except BaseException:
            future.set_result(None)  # waiters fall back to their own call
            raise
        finally:
            del self._inflight[key]

    async def _across_processes(
        self, key: str, compute: Callable[[], Awaitable[CachedAnswer | None]], deadline: float
    ) -> tuple[CachedAnswer | None, bool]:
        lease = _LEASE + key
        waited = False
        while True:
            if self._cache.add(lease, self._owner, expire=self.lease_s):
                try:
                    # Another process may have finished between our miss and our lease.
                    data = self._cache.get(_ANSWER + key) if waited else None
                    if data is not None:
                        return CachedAnswer.from_dict(data), True
                    return await compute(), False
                finally:
                    self._cache.delete(lease)
            if not waited:
                self.singleflight_waits += 1
                waited = True
            while self._cache.get(lease) is not None:
                data = self._cache.get(_ANSWER + key)
                if data is not None:
                    return CachedAnswer.from_dict(data), True
                if time.monotonic() >= deadline:
                    raise SingleFlightTimeout(f"another planner process is still deciding request {key[:12]}")
                await asyncio.sleep(self.poll_s)
            data = self._cache.get(_ANSWER + key)
            if data is not None:
                return CachedAnswer.from_dict(data), True

    def stats(self) -> CacheStats:
        return CacheStats(
            hits=self.hits,
            misses=self.misses,
            count=len(self._cache),  # answers, plus any lease held right now
            size_bytes=self._cache.volume(),
            directory=str(self.directory),
            ttl_s=self.ttl_s,
            size_limit_bytes=self.size_limit_bytes,
            singleflight_waits=self.singleflight_waits,
        )

    def check(self) -> str | None:
        """None when the cache can be written and read back, else the reason."""
        probe = f"probe:{self._owner}"
        try:
            self._cache.set(probe, 1, expire=60)
            if self._cache.get(probe) != 1:
                return f"cache {self.directory} did not read back a probe"
            self._cache.delete(probe)
        except Exception as exc:  # diskcache raises sqlite3 and OS errors alike
            return f"cache {self.directory} unusable: {exc}"
        return None

    def close(self) -> None:
        self._cache.close()
