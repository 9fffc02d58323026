"""The two store interfaces the planner's pipeline and routes use, whatever holds the data.

`AnswerStore`: the answer cache with single-flight (embedded: cache.AnswerCache on diskcache;
shared: stores.redis_cache.RedisAnswerCache). Its calls are coroutines, since a networked
store answers over a socket on the event loop; the embedded one answers at once.

`TraceBackend`: the trace store (embedded: traces.TraceStore on SQLite; shared:
stores.postgres_traces.PostgresTraceStore). Its calls are plain methods: both keep a writer
thread of their own and the routes that read them run in the thread pool.

The caller gets one from stores.open_cache / stores.open_traces and never imports a backend.
"""

from __future__ import annotations

import abc
import asyncio
from collections.abc import Awaitable, Callable, Sequence
from concurrent.futures import Future
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the implementations import this module
    from lgrl_planner.cache import CachedAnswer, CacheStats
    from lgrl_planner.traces import RunSummary, Trace, TracePage, TraceRecord


class AnswerStore(abc.ABC):
    """Answers by cache key (cache.cache_key), immutable once written, and single-flight."""

    hits: int
    misses: int

    @abc.abstractmethod
    async def lookup(self, keys: Sequence[str]) -> list[CachedAnswer | None]:
        """The answer under each key, or None (a miss: absent, expired, unreadable, store down)."""

    @abc.abstractmethod
    def recent(self, key: str) -> CachedAnswer | None:
        """The answer this process holds in memory for key, if any; no store round trip."""

    @abc.abstractmethod
    async def store(self, key: str, answer: CachedAnswer, *, durable: bool) -> None:
        """Cache an answer. durable: readable by every process and replica when this returns
        (what the single-flight lease needs); else within milliseconds, in the background."""

    def __init__(self) -> None:
        self._inflight: dict[str, asyncio.Future[CachedAnswer | None]] = {}
        self.singleflight_waits = 0

    async def single_flight(
        self,
        key: str,
        compute: Callable[[], Awaitable[CachedAnswer | None]],
        *,
        deadline: float,
        across_processes: bool = True,
    ) -> tuple[CachedAnswer | None, bool]:
        """(answer, shared): compute once per key across callers and, with across_processes,
        every process sharing the store. deadline: a time.monotonic() value.

        `compute` returns the answer to share, or None when it has none worth caching (its
        caller then answers from its own result). `shared` is True when this caller reused
        another's answer. Callers in this process wait on one future per key; the first of
        them goes on to `_single_flight_across`, the store's own lease between processes."""
        pending = self._inflight.get(key)
        if pending is not None:
            self.singleflight_waits += 1
            answer = await asyncio.shield(pending)
            if answer is not None:
                return answer, True
            return await compute(), False  # the owner had nothing cacheable: compute our own
        future: asyncio.Future[CachedAnswer | None] = asyncio.get_running_loop().create_future()
        self._inflight[key] = future
        try:
            if across_processes:
                answer, shared = await self._single_flight_across(key, compute, deadline)
            else:
                answer, shared = await compute(), False
            future.set_result(answer)
            return answer, shared
        except BaseException:
            future.set_result(None)  # waiters fall back to their own call
            raise
        finally:
            del self._inflight[key]

    @abc.abstractmethod
    async def _single_flight_across(
        self, key: str, compute: Callable[[], Awaitable[CachedAnswer | None]], deadline: float
    ) -> tuple[CachedAnswer | None, bool]:
        """One caller per key among the processes (or replicas) sharing the store computes;
        the others wait for its stored answer until `deadline` (SingleFlightTimeout past it)."""

    @abc.abstractmethod
    async def astats(self) -> CacheStats: ...

    @abc.abstractmethod
    async def acheck(self) -> str | None:
        """None when the store is usable, else why not (for /readyz; never a credential)."""

    @abc.abstractmethod
    async def aclose(self) -> None: ...


class TraceBackend(abc.ABC):
    """Every decision, idempotent by trace id, with filters, pages and retention."""

    @abc.abstractmethod
    def add(self, records: Sequence[TraceRecord]) -> Future:
        """Queue records for the writer; the future resolves when they are committed or not."""

    @property
    @abc.abstractmethod
    def pending(self) -> int:
        """Records queued and not yet committed: what backpressure is measured on."""

    @abc.abstractmethod
    def flush(self, timeout_s: float = 30.0) -> None: ...

    @abc.abstractmethod
    def enforce_retention(self, now: float | None = None) -> int: ...

    @abc.abstractmethod
    def get(self, trace_id: str) -> Trace | None: ...

    @abc.abstractmethod
    def list(
        self,
        *,
        run_id: str | None = None,
        episode_id: str | None = None,
        backend: str | None = None,
        cached: bool | None = None,
        limit: int = 50,
        cursor: str | None = None,
    ) -> TracePage: ...

    @abc.abstractmethod
    def runs(self) -> list[RunSummary]: ...

    @abc.abstractmethod
    def count(self) -> int: ...

    @abc.abstractmethod
    def check(self) -> str | None:
        """None when the store can be read and written, else why not (for /readyz)."""

    @abc.abstractmethod
    def close(self) -> None: ...
