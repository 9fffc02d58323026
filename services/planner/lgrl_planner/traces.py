"""The trace store: every decision the planner makes, in SQLite (WAL) under the data dir.

Writes go through one writer thread that commits whatever is queued in one transaction
(group commit), so concurrent requests share a commit and the event loop never waits on
SQLite; the writer also turns the records into rows (their JSON encoding is the biggest part
of a write), so a request only queues its records. `add` returns a future that resolves once
the rows are committed; records must not be changed after they are added. Answers do not wait
for it: every read first waits until what was queued before it is committed (`flush`), so a
trace id handed to a client can be read back at once from this process. Reads use one
connection per thread. Summary columns
carry the filters (with indexes); the rest of a record is one JSON document.

A data dir that cannot be written (read-only, full) does not stop decisions: a batch that cannot
be committed is rolled back whole (SQLite, so no half-written row is ever read back), its
records are counted as lost and the failure is logged once per kind (store_health.py); the
writer tries again with the next batch, and opens the database when it can. Reads that cannot
be answered raise TraceStoreUnavailable, which the API turns into a 503 saying why.
"""

from __future__ import annotations

import base64
import contextlib
import functools
import json
import logging
import queue
import sqlite3
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar, cast

from pydantic import BaseModel, Field

from lgrl_planner.store_health import StoreHealth, describe_error
from lgrl_planner.trace_codec import KnownContexts, context_json, join, pack, unpack
from lgrl_planner.stores.base import TraceBackend

log = logging.getLogger(__name__)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS traces (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    id TEXT NOT NULL UNIQUE,
    ts REAL NOT NULL,
    run_id TEXT NOT NULL,
    episode_id TEXT NOT NULL,
    env_id TEXT NOT NULL,
    step INTEGER NOT NULL,
    backend TEXT NOT NULL,
    model TEXT,
    cached INTEGER NOT NULL,
    valid INTEGER NOT NULL,
    subgoal TEXT,
    latency_ms REAL NOT NULL,
    prompt_tokens INTEGER NOT NULL,
    completion_tokens INTEGER NOT NULL,
    retries INTEGER NOT NULL,
    prompt_version TEXT,
    body TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS traces_run ON traces (run_id, seq);
CREATE INDEX IF NOT EXISTS traces_run_episode ON traces (run_id, episode_id, seq);
CREATE INDEX IF NOT EXISTS traces_episode ON traces (episode_id, seq);
CREATE INDEX IF NOT EXISTS traces_backend ON traces (backend, seq);
CREATE INDEX IF NOT EXISTS traces_cached ON traces (cached, seq);
CREATE INDEX IF NOT EXISTS traces_ts ON traces (ts);
CREATE TABLE IF NOT EXISTS readiness_probe (id INTEGER PRIMARY KEY CHECK (id = 1), ts REAL NOT NULL);
CREATE TABLE IF NOT EXISTS contexts (key TEXT PRIMARY KEY, ts REAL NOT NULL, body BLOB NOT NULL) WITHOUT ROWID;
"""
SCHEMA_VERSION = 2
"""1: world and description inline in every body (JSON text). 2: a decision's context (world less
step counters, description) stored once per cache key in `contexts`, named by `traces.context`;
bodies compressed (trace_codec). A version 1 file is migrated in place on open (one added
column); its rows are read as they are."""

_COLUMNS = (
    "id", "ts", "run_id", "episode_id", "env_id", "step", "backend", "model", "cached", "valid",
    "subgoal", "latency_ms", "prompt_tokens", "completion_tokens", "retries", "prompt_version", "body",
    "context",
)  # fmt: skip
_BODY_FIELDS = (
    "world", "description", "prompt", "raw_completion", "reasoning", "parsed_subgoal", "plan",
    "validation", "errors", "fallbacks", "attempts", "cache_key", "source_trace_id", "request_id",
)  # fmt: skip
# A body whose context is stored apart: the world's max_steps stays (step is a column).
_SHARED_BODY_FIELDS = ("max_steps", *(f for f in _BODY_FIELDS if f not in ("world", "description", "cache_key")))
CONTEXT_MARGIN_S = 3600.0
"""A context unreferenced by any trace is dropped by retention once it is this old: writers that
remember having written one re-assert it (which renews its ts) well within this time."""


class RawJSON(str):
    """JSON text that a TraceRecord field holds already encoded; row() writes it as it is."""


_SPLICED = ("parsed_subgoal", "plan")  # body fields that may be RawJSON


@dataclass
class TraceRecord:
    """One decision, as the pipeline saw it."""

    id: str
    ts: float
    run_id: str
    episode_id: str
    env_id: str
    step: int
    backend: str
    cached: bool
    valid: bool
    latency_ms: float
    world: str | dict[str, Any]  # JSON text of the WorldState, or the dict
    description: str
    model: str | None = None
    subgoal: str | None = None
    prompt: str | None = None
    raw_completion: str | None = None
    reasoning: str | None = None
    parsed_subgoal: dict[str, Any] | RawJSON | None = None
    plan: list[dict[str, Any]] | RawJSON = field(default_factory=list)
    validation: str = "ok"
    prompt_tokens: int = 0
    completion_tokens: int = 0
    retries: int = 0
    errors: list[str] = field(default_factory=list)
    fallbacks: list[str] = field(default_factory=list)
    attempts: list[dict[str, Any]] = field(default_factory=list)
    prompt_version: str | None = None
    cache_key: str | None = None
    source_trace_id: str | None = None
    request_id: str | None = None
    # The world less its step counters (canonical JSON, as the cache key hashed it) and its
    # max_steps: with a cache key, the record's context is stored once (trace_codec).
    planned_world: str | None = None
    max_steps: int | None = None

    @property
    def shares_context(self) -> bool:
        return self.planned_world is not None and self.cache_key is not None

    def context(self) -> tuple[str, bytes] | None:
        """(cache key, packed context) of a record whose context is stored apart, else None."""
        if not self.shares_context:
            return None
        return cast(str, self.cache_key), pack(context_json(cast(str, self.planned_world), self.description))

    def redact(self, redact: Callable[[str], str]) -> None:
        """Pass every text an LLM or its API wrote (which may quote a key it was sent) through
        `redact`; the world and the description are ours and hold none."""
        for name in ("prompt", "raw_completion", "reasoning", "subgoal", "validation"):
            if (value := getattr(self, name)) is not None:
                setattr(self, name, redact(value))
        self.errors = [redact(e) for e in self.errors]
        if self.attempts:
            self.attempts = json.loads(redact(json.dumps(self.attempts)))

    def row(self) -> tuple[Any, ...]:
        # By hand, not dataclasses.asdict: that deep-copies the world, the hot path's biggest cost.
        # The world arrives as JSON text already (or a dict, encoded here); it is spliced in as is.
        # RawJSON fields (a hit's subgoal and plan, encoded once per cached answer) likewise.
        raw = {k: v for k in _SPLICED if isinstance(v := getattr(self, k), RawJSON)}
        spliced = "".join(f'"{k}":{v},' for k, v in raw.items())
        if self.shares_context:
            rest = json.dumps({k: getattr(self, k) for k in _SHARED_BODY_FIELDS if k not in raw}, separators=(",", ":"))
            body = "{" + spliced + rest[1:]
        else:
            world = self.world if isinstance(self.world, str) else json.dumps(self.world, separators=(",", ":"))
            rest = json.dumps({k: getattr(self, k) for k in _BODY_FIELDS if k != "world" and k not in raw}, separators=(",", ":"))
            body = '{"world":' + world + "," + spliced + rest[1:]
        values = {"cached": int(self.cached), "valid": int(self.valid), "body": pack(body),
                  "context": self.cache_key if self.shares_context else None}
        return tuple(values[c] if c in values else getattr(self, c) for c in _COLUMNS)


class Trace(BaseModel):
    """One decision as the API shows it."""

    id: str
    ts: float = Field(description="unix time of the decision")
    run_id: str
    episode_id: str
    env_id: str
    step: int
    backend: str = Field(description="the backend that answered (on a hit: the one that answered first)")
    model: str | None
    cached: bool
    valid: bool = Field(description="the subgoal parsed and fits the world")
    subgoal: str | None
    latency_ms: float
    prompt_tokens: int
    completion_tokens: int
    retries: int
    prompt_version: str | None
    world: dict[str, Any]
    description: str
    prompt: str | None
    raw_completion: str | None
    reasoning: str | None
    parsed_subgoal: dict[str, Any] | None
    plan: list[dict[str, Any]]
    validation: str
    errors: list[str]
    fallbacks: list[str]
    attempts: list[dict[str, Any]]
    cache_key: str | None
    source_trace_id: str | None = Field(description="on a hit: the decision whose answer was reused")
    request_id: str | None = Field(default=None, description="the request's idempotency key, when it sent one")


class TracePage(BaseModel):
    traces: list[Trace]
    next_cursor: str | None = Field(description="pass as ?cursor= for the next (older) page; null at the end")


class RunSummary(BaseModel):
    run_id: str
    decisions: int
    cached: int
    episodes: int
    first_seen: float
    last_seen: float


class CursorError(ValueError):
    """A cursor this store did not hand out."""


class TraceStoreUnavailable(RuntimeError):
    """The database cannot be opened, read or written now; the message says which and why."""


# A trace with its context (NULL for a first-layout row, whose body holds its world).
_SELECT = "SELECT t.*, c.body AS context_body FROM traces t LEFT JOIN contexts c ON c.key = t.context"
# A context seen again renews its ts, so retention keeps it (trace_codec.KnownContexts).
_CONTEXT_SQL = "INSERT INTO contexts (key, ts, body) VALUES (?, ?, ?) ON CONFLICT (key) DO UPDATE SET ts = excluded.ts"


def row_to_trace(row: dict[str, Any]) -> Trace:
    """A stored row (its columns, `body`, `context` and the joined `context_body`) as a Trace;
    both stores' rows, of either layout."""
    context, context_body = row.pop("context", None), row.pop("context_body", None)
    body = row.pop("body")
    row.pop("seq", None)
    data = {**row, **json.loads(unpack(body))}
    if context is not None:
        data["cache_key"] = context
        if context_body is None:  # cannot happen while retention keeps referenced contexts
            data.update(world={}, description="(context not found)")
            data.pop("max_steps", None)
    data = join(data, context_body)
    data["cached"] = bool(data["cached"])
    data["valid"] = bool(data["valid"])
    return Trace.model_validate(data)


_Method = TypeVar("_Method", bound=Callable[..., Any])


def _reads(method: _Method) -> _Method:
    """A read of the store: an SQLite error becomes TraceStoreUnavailable (a 503, not a 500)."""

    @functools.wraps(method)
    def read(self: TraceStore, *args: Any, **kwargs: Any) -> Any:
        try:
            return method(self, *args, **kwargs)
        except sqlite3.Error as exc:
            raise TraceStoreUnavailable(f"trace store {self.path} cannot be read: {describe_error(exc)}") from exc

    return cast(_Method, read)


def encode_cursor(seq: int) -> str:
    return base64.urlsafe_b64encode(f"s{seq}".encode()).decode().rstrip("=")


def page_query(
    select: str, mark: str, *, run_id: str | None, episode_id: str | None, backend: str | None,
    cached: bool | None, cursor: str | None, limit: int,
) -> tuple[str, tuple[Any, ...]]:
    """The SQL and arguments of one page of `TraceBackend.list`, newest first, one row past the
    page (so the caller knows whether there is another); `mark` is the driver's placeholder
    (`?` for sqlite3, `%s` for psycopg)."""
    where, args = [], []
    for column, value in (("run_id", run_id), ("episode_id", episode_id), ("backend", backend)):
        if value is not None:
            where.append(f"t.{column} = {mark}")
            args.append(value)
    if cached is not None:
        where.append(f"t.cached = {mark}")
        args.append(int(cached))
    if cursor is not None:
        where.append(f"t.seq < {mark}")
        args.append(decode_cursor(cursor))
    sql = select + (" WHERE " + " AND ".join(where) if where else "") + f" ORDER BY t.seq DESC LIMIT {mark}"
    return sql, (*args, limit + 1)


def page_of(rows: Sequence[Any], limit: int, to_trace: Callable[[Any], Trace]) -> TracePage:
    """The TracePage of `page_query`'s rows: the first `limit` of them, and a cursor when the
    extra row says there is another page."""
    more = len(rows) > limit
    rows = rows[:limit]
    return TracePage(traces=[to_trace(r) for r in rows], next_cursor=encode_cursor(rows[-1]["seq"]) if more else None)


# `TraceBackend.runs`, the same SQL for SQLite and Postgres.
RUNS_SQL = ("SELECT run_id, COUNT(*) AS decisions, SUM(cached) AS cached, COUNT(DISTINCT episode_id) AS episodes,"
            " MIN(ts) AS first_seen, MAX(ts) AS last_seen FROM traces GROUP BY run_id ORDER BY last_seen DESC")


def decode_cursor(cursor: str) -> int:
    try:
        raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)).decode()
        if not raw.startswith("s"):
            raise ValueError
        return int(raw[1:])
    except (ValueError, UnicodeDecodeError) as exc:
        raise CursorError(f"invalid cursor {cursor[:40]!r}: pass back a next_cursor from /v1/traces") from exc


@dataclass
class _Job:
    records: Sequence[TraceRecord]
    done: Future


class TraceStore(TraceBackend):
    """The embedded TraceBackend: SQLite (WAL) under the data dir."""

    def __init__(
        self,
        path: Path,
        *,
        max_rows: int | None = None,
        max_age_s: float | None = None,
        health: StoreHealth | None = None,
    ) -> None:
        self.path = path
        self.max_rows = max_rows
        self.max_age_s = max_age_s
        self.health = health or StoreHealth("traces")
        self._local = threading.local()
        self._schema_lock = threading.Lock()
        self._schema_ready = False
        self._ensure_schema()  # when it fails, the planner still starts: the writer tries again
        self._pending = 0
        self._pending_lock = threading.Lock()
        self._contexts_dropped = threading.Event()  # retention tells the writer to forget what it stored
        self._queue: queue.SimpleQueue[_Job | None] = queue.SimpleQueue()
        self._writer = threading.Thread(target=self._write_loop, name="trace-writer", daemon=True)
        self._closed = False
        self._writer.start()

    # --- connections ------------------------------------------------------------------------
    def _connect(self) -> sqlite3.Connection:
        conn = sqlite3.connect(self.path, timeout=30.0, isolation_level=None, check_same_thread=False)
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=NORMAL")  # durable across process crashes; WAL keeps it consistent
        conn.execute("PRAGMA busy_timeout=30000")  # several --workers processes share the file
        return conn

    def _ensure_schema(self) -> str | None:
        """Create the data dir and the tables unless that is done; None once they exist, else why not."""
        with self._schema_lock:
            if self._schema_ready:
                return None
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                conn = self._connect()
                try:
                    conn.executescript(_SCHEMA)
                    columns = {r[1] for r in conn.execute("PRAGMA table_info(traces)")}
                    if "context" not in columns:  # a version 1 file: its rows stay as they are
                        conn.execute("ALTER TABLE traces ADD COLUMN context TEXT")
                    conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
                finally:
                    conn.close()
            except (OSError, sqlite3.Error) as exc:
                failure = describe_error(exc)
                self.health.failed("open", failure)
                return failure
            self._schema_ready = True
        self.health.succeeded()
        return None

    def _reader(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            failure = None if self._schema_ready else self._ensure_schema()
            if failure is not None:
                raise TraceStoreUnavailable(f"trace store {self.path} cannot be opened: {failure}")
            try:
                conn = self._connect()
            except sqlite3.Error as exc:
                raise TraceStoreUnavailable(f"trace store {self.path} cannot be opened: {describe_error(exc)}") from exc
            conn.row_factory = sqlite3.Row
            self._local.conn = conn
        return conn

    # --- writes -----------------------------------------------------------------------------
    def add(self, records: Sequence[TraceRecord]) -> Future:
        """Queue records for the writer; the future resolves when they are committed."""
        done: Future = Future()
        if self._closed:
            done.set_exception(RuntimeError("trace store is closed"))
            return done
        with self._pending_lock:
            self._pending += len(records)
        self._queue.put(_Job(records, done))
        return done

    @property
    def pending(self) -> int:
        """Records queued and not yet committed (or failed): what the writer is behind by."""
        return self._pending

    def flush(self, timeout_s: float = 30.0) -> None:
        """Wait until everything queued so far is committed or has failed (a read then sees what is there)."""
        if not self._closed:
            self.add([]).exception(timeout=timeout_s)

    def _write_loop(self) -> None:
        conn: sqlite3.Connection | None = None  # opened by _commit once the store can be opened
        # OR IGNORE: a retried decision (same request_id, same trace id) keeps its first record.
        sql = f"INSERT OR IGNORE INTO traces ({', '.join(_COLUMNS)}) VALUES ({', '.join('?' * len(_COLUMNS))})"
        known = KnownContexts()
        while True:
            job = self._queue.get()
            if job is None:
                break
            jobs = [job]
            stop = False
            while True:  # take everything queued meanwhile into the same commit
                try:
                    more = self._queue.get_nowait()
                except queue.Empty:
                    break
                if more is None:
                    stop = True
                    break
                jobs.append(more)
            rows: list[tuple[Any, ...]] = []
            contexts: dict[str, tuple[str, float, bytes]] = {}
            written: list[tuple[_Job, int]] = []
            now = time.time()
            if self._contexts_dropped.is_set():  # retention dropped contexts: store each again on its next use
                self._contexts_dropped.clear()
                known.forget()
            for j in jobs:
                try:
                    job_rows = [r.row() for r in j.records]
                    for r in j.records:
                        if r.shares_context and r.cache_key not in contexts and known.needed(r.cache_key, now):
                            key, body = cast(tuple[str, bytes], r.context())
                            contexts[key] = (key, now, body)
                except (TypeError, ValueError) as exc:  # a record that is not JSON: fail its own job only
                    log.error("trace records not written: %s", exc)
                    j.done.set_exception(exc)
                    continue
                rows.extend(job_rows)
                written.append((j, len(job_rows)))
            conn, error = self._commit(conn, sql, rows, list(contexts.values()))
            if error is None:
                known.stored(list(contexts), now)
            if error is not None:
                for j, _ in written:
                    j.done.set_exception(error)
            else:
                for j, n in written:
                    j.done.set_result(n)
            with self._pending_lock:
                self._pending -= sum(len(j.records) for j in jobs)
            if stop:
                break
        if conn is not None:
            conn.close()

    def _commit(
        self, conn: sqlite3.Connection | None, sql: str, rows: list[tuple[Any, ...]], contexts: list[tuple[str, float, bytes]]
    ) -> tuple[sqlite3.Connection | None, TraceStoreUnavailable | None]:
        """Commit rows in one transaction: (the writer's connection, None), or (it, why not) with
        the rows counted as lost. No rows (a flush) need no store and always succeed."""
        if not rows:
            return conn, None
        try:
            if conn is None:
                failure = self._ensure_schema()
                if failure is not None:
                    self.health.failed("open", failure, records=len(rows))
                    return None, TraceStoreUnavailable(f"trace store {self.path} cannot be opened: {failure}")
                conn = self._connect()
            conn.execute("BEGIN IMMEDIATE")
            # Contexts first, in the same transaction: a trace is never committed without its own.
            conn.executemany(_CONTEXT_SQL, contexts)
            conn.executemany(sql, rows)
            conn.execute("COMMIT")
        except sqlite3.Error as exc:  # a read-only or full disk: SQLite rolls the batch back whole
            if conn is not None and conn.in_transaction:
                with contextlib.suppress(sqlite3.Error):  # a failed ROLLBACK must not stop the writer
                    conn.execute("ROLLBACK")
            self.health.failed("write", exc, records=len(rows))
            error = TraceStoreUnavailable(f"trace store {self.path}: write failed: {describe_error(exc)}")
            error.__cause__ = exc
            return conn, error
        self.health.succeeded()
        return conn, None

    def enforce_retention(self, now: float | None = None) -> int:
        """Drop decisions older than max_age_s and beyond max_rows; the number dropped."""
        now = time.time() if now is None else now
        try:
            conn = self._reader()
        except TraceStoreUnavailable:
            return 0  # nothing to drop from a store that cannot be opened; the writer reports it
        dropped = 0
        try:
            if self.max_age_s is not None:
                dropped += conn.execute("DELETE FROM traces WHERE ts < ?", (now - self.max_age_s,)).rowcount
            if self.max_rows is not None:
                row = conn.execute("SELECT seq FROM traces ORDER BY seq DESC LIMIT 1 OFFSET ?", (self.max_rows,)).fetchone()
                if row is not None:
                    dropped += conn.execute("DELETE FROM traces WHERE seq <= ?", (row[0],)).rowcount
            if dropped:
                gone = conn.execute(
                    "DELETE FROM contexts WHERE ts < ? AND key NOT IN (SELECT context FROM traces WHERE context IS NOT NULL)",
                    (now - CONTEXT_MARGIN_S,),
                ).rowcount
                if gone:
                    self._contexts_dropped.set()
        except sqlite3.Error as exc:  # a full disk: logged once per kind; retention runs again later
            self.health.failed("retention", exc)
        if dropped:
            log.info("trace retention dropped %d decisions", dropped)
        return dropped

    # --- reads ------------------------------------------------------------------------------
    @staticmethod
    def _to_trace(row: sqlite3.Row) -> Trace:
        return row_to_trace({k: row[k] for k in row.keys()})

    @_reads
    def get(self, trace_id: str) -> Trace | None:
        self.flush()
        row = self._reader().execute(_SELECT + " WHERE t.id = ?", (trace_id,)).fetchone()
        return None if row is None else self._to_trace(row)

    @_reads
    def list(
        self,
        *,
        run_id: str | None = None,
        episode_id: str | None = None,
        backend: str | None = None,
        cached: bool | None = None,
        limit: int = 50,
        cursor: str | None = None,
    ) -> TracePage:
        """Newest first; `cursor` continues after the last decision of the previous page."""
        self.flush()
        sql, args = page_query(_SELECT, "?", run_id=run_id, episode_id=episode_id, backend=backend, cached=cached,
                               cursor=cursor, limit=limit)
        return page_of(self._reader().execute(sql, args).fetchall(), limit, self._to_trace)

    @_reads
    def runs(self) -> list[RunSummary]:
        self.flush()
        return [RunSummary(**dict(r)) for r in self._reader().execute(RUNS_SQL).fetchall()]

    @_reads
    def count(self) -> int:
        self.flush()
        return self._reader().execute("SELECT COUNT(*) FROM traces").fetchone()[0]

    def check(self) -> str | None:
        """None when the store can be read and written and no write failed lately, else the reason."""
        if self._closed or not self._writer.is_alive():
            return "trace writer is not running"
        try:
            conn = self._reader()
            conn.execute("SELECT 1 FROM traces LIMIT 1").fetchall()
            # A real commit, one row rewritten: only a write finds out that the disk is full.
            conn.execute("INSERT OR REPLACE INTO readiness_probe (id, ts) VALUES (1, ?)", (time.time(),))
        except TraceStoreUnavailable as exc:
            return str(exc)
        except sqlite3.Error as exc:
            self.health.failed("write", exc)
            return f"trace store {self.path} unusable: {describe_error(exc)}"
        # A one-row probe can fit where a batch of traces did not: recent failures count too.
        failure = self.health.reason()
        return None if failure is None else f"trace store {self.path}: {failure}"

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._queue.put(None)
        self._writer.join(timeout=10)
        conn = getattr(self._local, "conn", None)
        if conn is not None:
            conn.close()
