"""RedisAnswerCache: the answer cache in Redis, shared by every planner replica that names it.

`LGRL_PLANNER_CACHE_URL=redis://HOST:PORT/DB`. Keys live under `lgrl:v1:` (v1: the layout below;
`lgrl:schema` holds the version this planner writes, set on first contact):
- `a:<cache key>`: an answer as JSON (CachedAnswer.to_dict), with the TTL as its expiry;
- `l:<cache key>`: a single-flight lease, the owner's token, with `singleflight_lease_s` expiry;
- `index`: a sorted set of the answers' keys by the time they were stored, which bounds the cache
  to `cache_max_entries`: past it, the oldest stored are evicted (and members whose answer has
  expired are dropped). Redis's own `maxmemory` policy is a second bound for the operator.

Single-flight across replicas: the first replica to miss takes the lease (SET NX PX), checks once
more for an answer (another replica may have finished meanwhile), calls the backend, writes the
answer and then releases the lease (compare-and-delete, so a lease that expired and was taken by
another replica is not deleted). The others poll for the answer until the lease is gone, then
take it in turn if no answer came (the owner had nothing worth caching, or died). Within one
process identical requests share one future first, so one caller per replica polls.

In front of Redis each process keeps the same bounded memory tier as the embedded cache
(cache._MemoryTier); entries are immutable (the key hashes everything the answer depends on), so
a replica can never hold a stale answer. An answer read from Redis is kept in memory for at most
the TTL from that read.

Faults: every operation has `store_timeout_s` (connect and socket) and no client retries. A
failed or timed-out operation marks Redis down for `store_retry_s`: meanwhile lookups are misses,
answers are kept in memory only and single-flight stays within the process, so decisions go on
at the backend's pace without waiting on a dead socket per request. /readyz pings Redis each time
it is asked and names the cache as down until a ping and the writes succeed again. The URL (it
may carry a password) is never logged or shown: describe() gives it with the password masked.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import time
import uuid
from collections.abc import Awaitable, Callable, Sequence
from typing import Any

import redis.asyncio as aioredis
from redis.asyncio.retry import Retry
from redis.backoff import NoBackoff
from redis.exceptions import RedisError

from lgrl_planner.cache import CachedAnswer, CacheStats, CorruptAnswer, SingleFlightTimeout, _MemoryTier
from lgrl_planner.settings import Settings, redact_url
from lgrl_planner.store_health import StoreHealth, describe_error
from lgrl_planner.stores.base import AnswerStore

log = logging.getLogger(__name__)

SCHEMA_VERSION = "1"
SCHEMA_KEY = "lgrl:schema"
PREFIX = f"lgrl:v{SCHEMA_VERSION}:"
_ANSWER, _LEASE, _INDEX = PREFIX + "a:", PREFIX + "l:", PREFIX + "index"
# What a Redis that is down, slow or refusing raises: redis-py's own errors (its timeouts and
# connection errors are RedisError), and OS or asyncio timeouts from below it.
_STORE_ERRORS = (RedisError, OSError, asyncio.TimeoutError)
# Deletes a lease only while it is still ours: one that expired may belong to another replica now.
_RELEASE = "if redis.call('get', KEYS[1]) == ARGV[1] then return redis.call('del', KEYS[1]) else return 0 end"
_TRIM_EVERY = 256  # writes between two checks of the size bound
_WRITE_QUEUE_MAX = 10_000  # background writes waiting for Redis; past it they are dropped (memory only)


class RedisAnswerCache(AnswerStore):
    def __init__(self, url: str, settings: Settings, *, health: StoreHealth | None = None) -> None:
        super().__init__()
        self.url = url
        self.display_url = redact_url(url)
        self.ttl_s = settings.cache_ttl_s
        self.max_entries = settings.cache_max_entries
        self.lease_s = settings.singleflight_lease_s
        self.poll_s = settings.singleflight_poll_s
        self.retry_s = settings.store_retry_s
        self.timeout_s = settings.store_timeout_s
        self.health = health or StoreHealth("cache")
        self._redis = aioredis.from_url(
            url,
            socket_timeout=self.timeout_s,
            socket_connect_timeout=self.timeout_s,
            retry=Retry(NoBackoff(), 0),  # a down store is handled here (marked down), not retried per call
            health_check_interval=0,
        )
        self._release = self._redis.register_script(_RELEASE)
        self._memory = _MemoryTier(settings.cache_memory_entries)
        self._owner = f"{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self._down_until = 0.0
        self._schema_checked = False
        self._writes: asyncio.Queue[tuple[str, str]] | None = None
        self._writer: asyncio.Task[None] | None = None
        self._since_trim = 0
        self.hits = 0
        self.misses = 0

    # --- the connection ---------------------------------------------------------------------
    def _up(self) -> bool:
        return time.monotonic() >= self._down_until

    def _failed(self, what: str, exc: BaseException | str, records: int = 0) -> None:
        self._down_until = time.monotonic() + self.retry_s
        self.health.failed(what, exc, records=records)

    async def _guarded(self, what: str, op: Callable[[], Awaitable[Any]], records: int = 0) -> tuple[bool, Any]:
        """(True, op's result), or (False, None) with Redis marked down when it failed or is down."""
        if not self._up():
            if records:
                self.health.failed(what, "Redis marked down after a failure; retried soon", records=records)
            return False, None
        try:
            if not self._schema_checked:
                await self._check_schema()
            result = await asyncio.wait_for(op(), timeout=self.timeout_s * 2)  # a bound above the socket's own
        except _STORE_ERRORS as exc:
            self._failed(what, exc, records)
            return False, None
        self.health.succeeded()
        return True, result

    async def _check_schema(self) -> None:
        await self._redis.set(SCHEMA_KEY, SCHEMA_VERSION, nx=True)
        found = await self._redis.get(SCHEMA_KEY)
        if found is not None and found.decode() != SCHEMA_VERSION:
            # Keys of another layout: this planner still works (its keys are under its own
            # prefix), but the operator should know two versions share one Redis.
            log.warning("Redis at %s holds cache schema %s; this planner writes %s under %s", self.display_url,
                        found.decode(), SCHEMA_VERSION, PREFIX)
        self._schema_checked = True

    def _expiry(self) -> float | None:
        return None if self.ttl_s is None else time.time() + self.ttl_s

    def _ttl_ms(self) -> int | None:
        return None if self.ttl_s is None else max(1, int(self.ttl_s * 1000))

    # --- answers ----------------------------------------------------------------------------
    def _parse(self, key: str, raw: bytes | None) -> CachedAnswer | None:
        if raw is None:
            return None
        try:
            return CachedAnswer.from_dict(json.loads(raw))
        except (CorruptAnswer, ValueError) as exc:
            log.warning("cache entry %s does not parse (%s): answered as a miss", key[:14], describe_error(exc))
            return None

    async def _fetch(self, keys: Sequence[str]) -> list[CachedAnswer | None]:
        ok, raws = await self._guarded("read", lambda: self._redis.mget([_ANSWER + k for k in keys]))
        if not ok:
            return [None] * len(keys)
        return [self._parse(k, raw) for k, raw in zip(keys, raws)]

    async def lookup(self, keys: Sequence[str]) -> list[CachedAnswer | None]:
        found = [self._memory.get(k) for k in keys]
        missing = [i for i, a in enumerate(found) if a is None]
        if missing:
            for i, answer in zip(missing, await self._fetch([keys[i] for i in missing])):
                if answer is not None:
                    self._memory.put(keys[i], answer, self._expiry())
                    found[i] = answer
        self.hits += sum(a is not None for a in found)
        self.misses += sum(a is None for a in found)
        return found

    def recent(self, key: str) -> CachedAnswer | None:
        return self._memory.get(key)

    async def store(self, key: str, answer: CachedAnswer, *, durable: bool) -> None:
        self._memory.put(key, answer, self._expiry())
        data = json.dumps(answer.to_dict(), separators=(",", ":"))
        if durable:
            await self._write([(key, data)])
            return
        if self._writes is None:
            self._writes = asyncio.Queue()
            self._writer = asyncio.create_task(self._write_loop(), name="redis-cache-writer")
        if self._writes.qsize() >= _WRITE_QUEUE_MAX:
            self.health.failed("write", "background write queue full", records=1)
            return
        self._writes.put_nowait((key, data))

    async def _write(self, items: list[tuple[str, str]]) -> None:
        """SET each answer with its TTL and index it, in one round trip; then keep the size bound."""
        now = time.time()

        async def op() -> None:
            pipe = self._redis.pipeline(transaction=False)
            for key, data in items:
                pipe.set(_ANSWER + key, data, px=self._ttl_ms())
            pipe.zadd(_INDEX, {key: now for key, _ in items})
            await pipe.execute()

        ok, _ = await self._guarded("write", op, records=len(items))
        self._since_trim += len(items)
        # Checked every _TRIM_EVERY writes (a ZCARD round trip), sooner for a small bound.
        if ok and self._since_trim >= min(_TRIM_EVERY, max(1, self.max_entries // 4)):
            self._since_trim = 0
            await self._guarded("trim", lambda: self._trim(now))

    async def _trim(self, now: float) -> None:
        if self.ttl_s is not None:  # members whose answer has expired
            await self._redis.zremrangebyscore(_INDEX, "-inf", now - self.ttl_s)
        excess = await self._redis.zcard(_INDEX) - self.max_entries
        if excess > 0:
            oldest = [member for member, _ in await self._redis.zpopmin(_INDEX, excess)]
            if oldest:
                await self._redis.delete(*(_ANSWER + m.decode() for m in oldest))

    async def _write_loop(self) -> None:
        assert self._writes is not None
        while True:
            items = [await self._writes.get()]
            while not self._writes.empty() and len(items) < 512:
                items.append(self._writes.get_nowait())
            try:
                await self._write(items)
            except Exception as exc:  # broad: this task must outlive any one batch
                log.error("cache writer: %s", describe_error(exc))
            finally:
                for _ in items:
                    self._writes.task_done()

    async def flush(self) -> None:
        """Wait until the background writes queued so far have been tried."""
        if self._writes is not None:
            await self._writes.join()

    # --- single-flight ----------------------------------------------------------------------
    async def _single_flight_across(
        self, key: str, compute: Callable[[], Awaitable[CachedAnswer | None]], deadline: float
    ) -> tuple[CachedAnswer | None, bool]:
        lease, token = _LEASE + key, f"{self._owner}-{uuid.uuid4().hex[:8]}"
        px = max(1, int(self.lease_s * 1000))
        waited = False
        while True:
            ok, leased = await self._guarded("lease", lambda: self._redis.set(lease, token, nx=True, px=px))
            if not ok:
                # Redis down: a duplicate backend call on another replica beats no answer.
                return await compute(), False
            if leased:
                try:
                    if waited:  # another replica may have answered between our miss and our lease
                        answer = (await self._fetch([key]))[0]
                        if answer is not None:
                            return answer, True
                    return await compute(), False
                finally:
                    await self._guarded("lease", lambda: self._release(keys=[lease], args=[token]))
            if not waited:
                self.singleflight_waits += 1
                waited = True
            while True:  # another replica holds the lease: poll for its answer
                async def poll() -> list[Any]:
                    pipe = self._redis.pipeline(transaction=False)
                    pipe.get(_ANSWER + key)
                    pipe.exists(lease)
                    return await pipe.execute()

                ok, polled = await self._guarded("read", poll)
                if not ok:
                    return await compute(), False
                raw, held = polled
                if (answer := self._parse(key, raw)) is not None:
                    self._memory.put(key, answer, self._expiry())
                    return answer, True
                if not held:
                    break  # released without an answer (or expired): try to take it ourselves
                if time.monotonic() >= deadline:
                    raise SingleFlightTimeout(f"another planner replica is still deciding request {key[:12]}")
                await asyncio.sleep(self.poll_s)

    # --- stats, readiness -------------------------------------------------------------------
    async def astats(self) -> CacheStats:
        await self.flush()

        async def op() -> tuple[int, int]:
            count = await self._redis.zcard(_INDEX)
            memory = await self._redis.info("memory")
            return count, int(memory.get("used_memory", 0))

        ok, figures = await self._guarded("read", op)
        count, size_bytes = figures if ok else (0, 0)
        return CacheStats(
            hits=self.hits,
            misses=self.misses,
            count=count,
            size_bytes=size_bytes,  # the Redis server's used_memory: Redis does not size a key range
            directory=self.display_url,
            ttl_s=self.ttl_s,
            size_limit_bytes=0,
            singleflight_waits=self.singleflight_waits,
            memory_entries=len(self._memory),
            disk_error=None if ok else (self.health.reason() or "Redis unreachable"),
        )

    async def acheck(self) -> str | None:
        # A ping whether or not Redis is marked down: this is how readiness sees it come back.
        probe = PREFIX + f"probe:{self._owner}"
        try:
            async def op() -> Any:
                pipe = self._redis.pipeline(transaction=False)
                pipe.set(probe, "1", px=60_000)
                pipe.get(probe)
                pipe.delete(probe)
                return await pipe.execute()

            _, value, _ = await asyncio.wait_for(op(), timeout=self.timeout_s * 2)
        except _STORE_ERRORS as exc:
            self._failed("ping", exc)
            return f"cache Redis at {self.display_url} unreachable: {describe_error(exc)}"
        if value != b"1":
            return f"cache Redis at {self.display_url} did not read back a probe"
        # The probe was a real write: Redis is writable again, so end the down state at once
        # rather than after the failure window (decisions use it again from now on).
        self._down_until = 0.0
        self.health.succeeded()
        return None

    async def aclose(self) -> None:
        if self._writer is not None:
            if self._up():
                try:
                    await asyncio.wait_for(self.flush(), timeout=5.0)
                except asyncio.TimeoutError:
                    log.warning("cache writer: answers still queued at shutdown are kept by no store")
            self._writer.cancel()
        await self._redis.aclose()
