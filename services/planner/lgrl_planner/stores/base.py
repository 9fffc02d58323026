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

    @abc.abstractmethod
    async def single_flight(
        self,
        key: str,
        compute: Callable[[], Awaitable[CachedAnswer | None]],
        *,
        deadline: float,
        across_processes: bool = True,
    ) -> tuple[CachedAnswer | None, bool]:
        """(answer, shared): compute once per key across callers and, with across_processes,
        every process sharing the store. deadline: a time.monotonic() value."""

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
