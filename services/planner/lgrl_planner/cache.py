"""The answer cache (diskcache under the data dir), its key, and single-flight.

Key: sha256 of the canonical JSON (sorted keys, compact separators) of everything that can
change an answer: the backend identity from the chain (backend, model, decoding parameters,
prompt version), and every input of the prompt (mission, observability, rendered description,
whole history), followed by the world state's own canonical JSON without its step counters,
since the rule backend plans on the world and not only on its description. `step` and
`max_steps` enter no prompt and no plan, so leaving them out lets an agent that comes back to
the same situation later in an episode (or in another episode) hit.

Two tiers: diskcache is the shared, persistent store that every `--workers` process and every
restart sees; in front of it each process keeps a bounded in-memory LRU of the answers it has
read or written, so a hit costs a dict lookup instead of an SQLite query. That is safe across
processes because an entry is immutable: its key is the hash of everything the answer depends
on, so no process can ever hold a stale answer under it (an entry another process evicted from
disk is still a valid answer). The LRU honours the TTL of each entry.

Single-flight: identical requests in flight at once make one backend call. Within a process
the first caller owns an asyncio future that the others await. Across `--workers` processes
the owner also takes a lease in the shared diskcache (an atomic `add`), and callers in other
processes poll for the answer until the lease is released or their deadline passes. The lease
costs two SQLite commits, more than a rule-backend decision itself, so callers whose chain is
local (no network, answers in well under a millisecond) skip it: a duplicate local decision in
another process is cheaper than the lease. Their answers also reach disk through a background
writer (`put_later`) that commits whatever is queued in one transaction; `put` writes through
at once, as the lease protocol needs (the answer is on disk before the lease goes).

A data dir that cannot be written (read-only, full) does not stop the planner: a disk tier that
does not open is retried every `retry_s`, a write that fails loses only that answer's persistence,
and both are counted and logged once per kind of failure (store_health.py); meanwhile answers
still come from the backend and from the memory tier, and single-flight stays within the
process. An entry read from disk is checked (CachedAnswer.from_dict) before it is used: one that
does not parse is dropped and answered as a miss.
"""

from __future__ import annotations

import asyncio
import functools
import hashlib
import json
import logging
import os
import queue
import sqlite3
import threading
import time
import uuid
from collections import OrderedDict
from collections.abc import Awaitable, Callable, Mapping, Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import diskcache
from pydantic import BaseModel, ValidationError

from lgrl_shared.schemas import Subgoal, WorldState

from lgrl_planner.store_health import StoreHealth, describe_error
from lgrl_planner.stores.base import AnswerStore

log = logging.getLogger(__name__)

_ANSWER = "a:"
_LEASE = "l:"
_FAILED = object()  # what AnswerCache._guarded returns when the disk tier raised
# What a failing disk tier raises: sqlite3 errors, OS errors (mkdir, files), and diskcache's
# Timeout when another process holds the database locked too long.
_STORE_ERRORS = (sqlite3.Error, OSError, diskcache.Timeout)


def canonical_json(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False)


def world_json(world: WorldState) -> str:
    """Canonical JSON text of a WorldState: pydantic writes a model's fields in their declared
    order whatever the order of the keys it was parsed from, so equal worlds give equal text."""
    return world.model_dump_json()


_NOT_PLANNED_ON = {"step", "max_steps"}


def planned_world_json(world: WorldState) -> str:
    """Canonical JSON of a WorldState less its step counters: the part of it a plan depends on."""
    return world.model_dump_json(exclude=_NOT_PLANNED_ON)


def cache_key(
    identity: Mapping[str, Any],
    world: WorldState,
    description: str,
    history: Sequence[Subgoal],
    *,
    planned_world: str | None = None,
) -> str:
    """The cache key of one decision; equal inputs give equal keys whatever their key order.

    sha256 over the canonical JSON of identity and prompt inputs, then a newline, then the
    world's canonical JSON less its step counters (`planned_world`, when the caller has it).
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
    digest.update((planned_world if planned_world is not None else planned_world_json(world)).encode())
    return digest.hexdigest()


class CorruptAnswer(ValueError):
    """A stored answer that does not parse: written by another version of the planner, or damaged."""


@dataclass(frozen=True)
class CachedAnswer:
    """What a hit gives back: enough to answer and to point at the decision it came from.

    A hit needs it as models (the response) and as JSON text (the trace): both are built on
    first use; the memory tier keeps the text, so a hit from memory does not encode it again.
    """

    subgoal: dict[str, Any]
    plan: list[dict[str, Any]]
    backend: str
    model: str | None
    trace_id: str

    @functools.cached_property
    def subgoal_model(self) -> Subgoal:
        return Subgoal.model_validate(self.subgoal)

    @functools.cached_property
    def plan_models(self) -> tuple[Subgoal, ...]:
        return tuple(Subgoal.model_validate(s) for s in self.plan)

    @functools.cached_property
    def subgoal_json(self) -> str:
        return json.dumps(self.subgoal, separators=(",", ":"))

    @functools.cached_property
    def plan_json(self) -> str:
        return json.dumps(self.plan, separators=(",", ":"))

    def to_dict(self) -> dict[str, Any]:
        return {"subgoal": self.subgoal, "plan": self.plan, "backend": self.backend, "model": self.model, "trace_id": self.trace_id}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> CachedAnswer:
        """The answer to_dict wrote, checked field by field; CorruptAnswer says what does not parse."""
        try:
            answer = cls(data["subgoal"], list(data["plan"]), data["backend"], data.get("model"), data["trace_id"])
            if not (isinstance(answer.backend, str) and isinstance(answer.trace_id, str) and isinstance(answer.model, str | None)):
                raise TypeError("backend and trace_id must be strings, model a string or null")
            # Parsed now rather than when the response is built: a bad entry is then a miss, not a 500.
            _ = (answer.subgoal_model, answer.plan_models)
        except ValidationError as exc:  # one line per field, without pydantic's links
            raise CorruptAnswer("; ".join(f"{'.'.join(map(str, e['loc'])) or 'value'}: {e['msg']}" for e in exc.errors(include_url=False))) from exc
        except (KeyError, TypeError, ValueError) as exc:
            raise CorruptAnswer(f"{type(exc).__name__}: {exc}") from exc
        return answer


class CacheStats(BaseModel):
    hits: int
    misses: int
    count: int
    size_bytes: int
    directory: str
    ttl_s: float | None
    size_limit_bytes: int
    singleflight_waits: int
    memory_entries: int = 0  # answers held by this process's in-memory tier
    disk_error: str | None = None  # why the disk tier is not open or did not answer, when it is not


class SingleFlightTimeout(TimeoutError):
    """Another process held the decision past this request's deadline."""


# What the memory tier keeps of an answer: (subgoal JSON, plan JSON, backend, model, trace id,
# expiry as unix time or None). A plain tuple of strings and numbers, because the garbage collector
# stops tracking such a tuple: a full collection visits every tracked object, and 20,000 answers
# kept as dicts and models made each one last a few hundred milliseconds, a latency spike.
_Entry = tuple[str, str, str, "str | None", str, "float | None"]


class _MemoryTier:
    """A bounded LRU of answers with their expiry."""

    def __init__(self, max_entries: int) -> None:
        self.max_entries = max_entries
        self._entries: OrderedDict[str, _Entry] = OrderedDict()

    def get(self, key: str) -> CachedAnswer | None:
        entry = self._entries.get(key)
        if entry is None:
            return None
        subgoal_json, plan_json, backend, model, trace_id, expires = entry
        if expires is not None and expires <= time.time():
            del self._entries[key]
            return None
        self._entries.move_to_end(key)
        answer = CachedAnswer(json.loads(subgoal_json), json.loads(plan_json), backend, model, trace_id)
        answer.__dict__.update(subgoal_json=subgoal_json, plan_json=plan_json)  # the cached_property values
        return answer

    def put(self, key: str, answer: CachedAnswer, expires: float | None) -> None:
        if self.max_entries <= 0:
            return
        self._entries[key] = (answer.subgoal_json, answer.plan_json, answer.backend, answer.model, answer.trace_id, expires)
        self._entries.move_to_end(key)
        if len(self._entries) > self.max_entries:
            self._entries.popitem(last=False)

    def __len__(self) -> int:
        return len(self._entries)


class _DiskWriter:
    """One thread that writes queued answers to diskcache, everything queued in one transaction
    (`write` gets each batch and deals with its failures)."""

    def __init__(self, write: Callable[[list[tuple[str, dict[str, Any]]]], None]) -> None:
        self._write = write
        self._queue: queue.SimpleQueue[tuple[str, dict[str, Any]] | Future | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._loop, name="cache-writer", daemon=True)
        self._thread.start()

    def put(self, key: str, data: dict[str, Any]) -> None:
        self._queue.put((key, data))

    def flush(self, timeout_s: float = 30.0) -> None:
        """Wait until everything queued so far is on disk."""
        if self._thread.is_alive():
            done: Future = Future()
            self._queue.put(done)
            done.result(timeout=timeout_s)

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join(timeout=30)

    def _loop(self) -> None:
        stop = False
        while not stop:
            items = [self._queue.get()]
            while True:
                try:
                    items.append(self._queue.get_nowait())
                except queue.Empty:
                    break
            answers = [i for i in items if isinstance(i, tuple)]
            if answers:
                self._write(answers)
            for item in items:
                if isinstance(item, Future):
                    item.set_result(None)
                elif item is None:
                    stop = True


class AnswerCache(AnswerStore):
    """The embedded AnswerStore: diskcache under the data dir, a memory tier in front."""

    def __init__(
        self,
        directory: Path,
        *,
        ttl_s: float | None,
        size_limit_bytes: int,
        lease_s: float,
        poll_s: float,
        memory_entries: int = 20_000,
        retry_s: float = 5.0,
        health: StoreHealth | None = None,
    ) -> None:
        super().__init__()
        self.directory = directory
        self.ttl_s = ttl_s
        self.size_limit_bytes = size_limit_bytes
        self.lease_s = lease_s
        self.poll_s = poll_s
        self.retry_s = retry_s
        self.health = health or StoreHealth("cache")
        self._cache: diskcache.Cache | None = None
        self._open_error: str | None = None
        self._next_open = 0.0
        self._open_lock = threading.Lock()
        self._disk()
        self._memory = _MemoryTier(memory_entries)
        self._writer = _DiskWriter(self._write_batch)
        self._owner = f"{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self.hits = 0
        self.misses = 0

    def _expiry(self) -> float | None:
        return None if self.ttl_s is None else time.time() + self.ttl_s

    # --- the disk tier ----------------------------------------------------------------------
    def _disk(self) -> diskcache.Cache | None:
        """The disk tier; None while it cannot be opened (tried again every retry_s)."""
        if self._cache is None and time.monotonic() >= self._next_open:
            with self._open_lock:
                if self._cache is None and time.monotonic() >= self._next_open:
                    self._open()
        return self._cache

    def _open(self) -> None:
        self._next_open = time.monotonic() + self.retry_s
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            cache = diskcache.Cache(str(self.directory), size_limit=self.size_limit_bytes, eviction_policy="least-recently-stored")
        except _STORE_ERRORS as exc:
            self._open_error = describe_error(exc)
            self.health.failed("open", self._open_error)
            return
        self._cache, self._open_error = cache, None
        self.health.succeeded()

    def _guarded(self, what: str, op: Callable[[], Any]) -> Any:
        """op() on the disk tier, or _FAILED (counted in the health) when the store raised."""
        try:
            return op()
        except _STORE_ERRORS as exc:
            self.health.failed(what, exc)
            return _FAILED

    def _write_batch(self, answers: list[tuple[str, dict[str, Any]]]) -> None:
        """Store answers in one transaction; a failure loses their persistence, never the answers."""
        cache = self._disk()
        if cache is None:
            self.health.failed("open", self._open_error or "not open", records=len(answers))
            return
        try:
            with cache.transact():
                for key, data in answers:
                    cache.set(key, data, expire=self.ttl_s)
        except Exception as exc:  # broad: this runs on the writer thread, which nothing may stop
            self.health.failed("write", exc, records=len(answers))
        else:
            self.health.succeeded()

    def _read(self, disk_key: str) -> tuple[CachedAnswer | None, float | None]:
        """(answer, expiry) on disk under disk_key; (None, None) when there is none, the disk
        tier cannot answer, or the entry does not parse (then it is dropped)."""
        cache = self._disk()
        if cache is None:
            return None, None
        try:
            data, expires = cache.get(disk_key, expire_time=True)
            if data is None:
                return None, None
            return CachedAnswer.from_dict(data), expires
        except _STORE_ERRORS as exc:  # the store failed, not the entry
            self.health.failed("read", exc)
            return None, None
        except Exception as exc:  # CorruptAnswer, or a value diskcache could not unpickle
            log.warning("cache entry %s does not parse (%s): dropped, answered as a miss", disk_key[:14], describe_error(exc))
            self._guarded("write", lambda: cache.delete(disk_key))
            return None, None

    # --- answers ----------------------------------------------------------------------------
    def get(self, key: str) -> CachedAnswer | None:
        answer = self._memory.get(key)
        if answer is None:
            answer, expires = self._read(_ANSWER + key)
            if answer is None:
                self.misses += 1
                return None
            self._memory.put(key, answer, expires)
        self.hits += 1
        return answer

    def recent(self, key: str) -> CachedAnswer | None:
        """The answer this process holds in memory for key, if any; not counted as a hit or a miss."""
        return self._memory.get(key)

    def put(self, key: str, answer: CachedAnswer) -> None:
        """Cache an answer, on disk before this returns (other processes can read it at once)
        unless the disk tier fails, which the health records."""
        self._memory.put(key, answer, self._expiry())
        self._write_batch([(_ANSWER + key, answer.to_dict())])

    def put_later(self, key: str, answer: CachedAnswer) -> None:
        """Cache an answer: in this process at once, on disk within milliseconds (background writer)."""
        self._memory.put(key, answer, self._expiry())
        self._writer.put(_ANSWER + key, answer.to_dict())

    def flush(self) -> None:
        """Wait until every put_later so far is on disk."""
        self._writer.flush()

    # --- AnswerStore: the interface the pipeline uses (diskcache answers without suspending) --
    async def lookup(self, keys: Sequence[str]) -> list[CachedAnswer | None]:
        return [self.get(key) for key in keys]

    async def store(self, key: str, answer: CachedAnswer, *, durable: bool) -> None:
        (self.put if durable else self.put_later)(key, answer)

    async def astats(self) -> CacheStats:
        return await asyncio.to_thread(self.stats)

    async def acheck(self) -> str | None:
        return await asyncio.to_thread(self.check)

    async def aclose(self) -> None:
        self.close()

    async def _single_flight_across(
        self, key: str, compute: Callable[[], Awaitable[CachedAnswer | None]], deadline: float
    ) -> tuple[CachedAnswer | None, bool]:
        cache = self._disk()
        lease = _LEASE + key
        waited = False
        while True:
            # A disk tier that cannot hold a lease leaves single-flight within this process:
            # a duplicate backend call in another process beats no answer.
            leased = _FAILED if cache is None else self._guarded("write", lambda: cache.add(lease, self._owner, expire=self.lease_s))
            if leased is _FAILED:
                return await compute(), False
            if leased:
                try:
                    # Another process may have finished between our miss and our lease.
                    answer = self._read(_ANSWER + key)[0] if waited else None
                    if answer is not None:
                        return answer, True
                    return await compute(), False
                finally:
                    self._guarded("write", lambda: cache.delete(lease))  # else it expires after lease_s
            if not waited:
                self.singleflight_waits += 1
                waited = True
            while (held := self._guarded("read", lambda: cache.get(lease))) is not None:
                if held is _FAILED:
                    return await compute(), False
                answer = self._read(_ANSWER + key)[0]
                if answer is not None:
                    return answer, True
                if time.monotonic() >= deadline:
                    raise SingleFlightTimeout(f"another planner process is still deciding request {key[:12]}")
                await asyncio.sleep(self.poll_s)
            answer = self._read(_ANSWER + key)[0]
            if answer is not None:
                return answer, True

    def stats(self) -> CacheStats:
        self.flush()
        cache = self._disk()
        count, size_bytes, disk_error = 0, 0, self._open_error
        if cache is not None:
            try:
                count, size_bytes = len(cache), cache.volume()  # answers, plus any lease held right now
            except _STORE_ERRORS as exc:
                disk_error = describe_error(exc)
        return CacheStats(
            hits=self.hits,
            misses=self.misses,
            count=count,
            size_bytes=size_bytes,
            disk_error=disk_error,
            directory=str(self.directory),
            ttl_s=self.ttl_s,
            size_limit_bytes=self.size_limit_bytes,
            singleflight_waits=self.singleflight_waits,
            memory_entries=len(self._memory),
        )

    def check(self) -> str | None:
        """None when the cache can be written and read back and no write failed lately, else the reason."""
        cache = self._disk()
        if cache is None:
            return f"cache {self.directory} cannot be opened: {self._open_error}"
        probe = f"probe:{self._owner}"
        try:
            cache.set(probe, 1, expire=60)
            if cache.get(probe) != 1:
                return f"cache {self.directory} did not read back a probe"
            cache.delete(probe)
        except Exception as exc:  # diskcache raises sqlite3 and OS errors alike
            self.health.failed("write", exc)
            return f"cache {self.directory} unusable: {describe_error(exc)}"
        # A small probe can fit where a batch of answers did not: recent failures count too.
        failure = self.health.reason()
        return None if failure is None else f"cache {self.directory}: {failure}"

    def close(self) -> None:
        self._writer.close()
        if self._cache is not None:
            self._cache.close()
