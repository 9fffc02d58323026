"""PostgresTraceStore: the trace store in Postgres, shared by every planner replica that names it.

`LGRL_PLANNER_TRACE_URL=postgresql://USER:PASS@HOST:PORT/DB`. The same tables as the SQLite
store's layout 2 (traces.py, trace_codec.py): summary columns with the same indexes, a compressed
body, a decision's context stored once per cache key in `contexts` (keys as their 32 bytes:
key_bytes); `lgrl_schema` holds the
version, and the schema is created on start under an advisory lock (two replicas starting at
once would otherwise race on CREATE TABLE). Same API as the SQLite store: idempotent by trace id
(ON CONFLICT DO NOTHING: a decision retried with its request_id, on this replica or another, is
stored once), the same filters, pages and retention, the same backpressure on `pending`.

Writes: one writer thread, group commit (everything queued goes into one transaction; contexts
then traces, each sorted by key, so two replicas' transactions take row locks in one order and
cannot deadlock). When Postgres is down, slow (a statement past its timeout) or refuses, the batch
is kept in memory, bounded by `trace_backlog_max_records` (beyond it the oldest are counted as
lost), answers go on without waiting, and the writer tries again every `store_retry_s`; once a
commit succeeds the backlog is written with it. Reads need the server: while it is down they
raise TraceStoreUnavailable (a 503 that says why) and /readyz names the trace store.

The URL may carry a password: it is never logged or shown (display_url masks it, and every
reason this store gives passes through _scrub).
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import queue
import re
import socket
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from typing import Any, TypeVar, cast
from urllib.parse import urlsplit

import psycopg
from psycopg.rows import dict_row

from lgrl_planner.settings import Settings, redact_url
from lgrl_planner.store_health import StoreHealth, describe_error
from lgrl_planner.stores.base import TraceBackend
from lgrl_planner.trace_codec import KnownContexts
from lgrl_planner.traces import (
    _COLUMNS,
    CONTEXT_MARGIN_S,
    RUNS_SQL,
    RunSummary,
    Trace,
    TracePage,
    TraceRecord,
    TraceStoreUnavailable,
    page_of,
    page_query,
    row_to_trace,
)

log = logging.getLogger(__name__)

SCHEMA_VERSION = 2  # the layout of traces.py's SCHEMA_VERSION 2; Postgres never had a version 1
_SCHEMA_LOCK = 0x4C47524C  # "LGRL": the advisory lock held while the schema is created
_SCHEMA = """
CREATE TABLE IF NOT EXISTS lgrl_schema (id INTEGER PRIMARY KEY CHECK (id = 1), version INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS traces (
    seq BIGSERIAL PRIMARY KEY,
    id TEXT NOT NULL UNIQUE,
    ts DOUBLE PRECISION NOT NULL,
    run_id TEXT NOT NULL,
    episode_id TEXT NOT NULL,
    env_id TEXT NOT NULL,
    step INTEGER NOT NULL,
    backend TEXT NOT NULL,
    model TEXT,
    cached SMALLINT NOT NULL,
    valid SMALLINT NOT NULL,
    subgoal TEXT,
    latency_ms DOUBLE PRECISION NOT NULL,
    prompt_tokens INTEGER NOT NULL,
    completion_tokens INTEGER NOT NULL,
    retries INTEGER NOT NULL,
    prompt_version TEXT,
    body BYTEA NOT NULL,
    context BYTEA
);
CREATE INDEX IF NOT EXISTS traces_run ON traces (run_id, seq);
CREATE INDEX IF NOT EXISTS traces_run_episode ON traces (run_id, episode_id, seq);
CREATE INDEX IF NOT EXISTS traces_episode ON traces (episode_id, seq);
CREATE INDEX IF NOT EXISTS traces_backend ON traces (backend, seq);
CREATE INDEX IF NOT EXISTS traces_cached ON traces (cached, seq);
CREATE INDEX IF NOT EXISTS traces_ts ON traces (ts);
CREATE TABLE IF NOT EXISTS contexts (key BYTEA PRIMARY KEY, ts DOUBLE PRECISION NOT NULL, body BYTEA NOT NULL);
CREATE TABLE IF NOT EXISTS readiness_probe (id TEXT PRIMARY KEY, ts DOUBLE PRECISION NOT NULL);
"""
_INSERT = f"INSERT INTO traces ({', '.join(_COLUMNS)}) VALUES ({', '.join(['%s'] * len(_COLUMNS))}) ON CONFLICT (id) DO NOTHING"
_CONTEXT = "INSERT INTO contexts (key, ts, body) VALUES (%s, %s, %s) ON CONFLICT (key) DO UPDATE SET ts = EXCLUDED.ts"
_SELECT = "SELECT t.*, c.body AS context_body FROM traces t LEFT JOIN contexts c ON c.key = t.context"

_CONTEXT_AT = _COLUMNS.index("context")
_HEX_KEY = re.compile(r"[0-9a-f]{64}")


def key_bytes(key: str) -> bytes:
    """A context key as stored: a cache key (sha256 hex, as the service makes them) as its 32
    bytes, which halves the key in `traces`, `contexts` and its index; any other text as a NUL
    and its UTF-8, never 32 bytes long (so the two cannot be confused)."""
    if _HEX_KEY.fullmatch(key):
        return bytes.fromhex(key)
    raw = b"\0" + key.encode()
    return raw + b"\0" if len(raw) == 32 else raw


def key_text(raw: bytes | memoryview) -> str:
    data = bytes(raw)
    return data.hex() if len(data) == 32 else data[1:].rstrip(b"\0").decode()


def _stored_row(row: tuple[Any, ...]) -> tuple[Any, ...]:
    key = row[_CONTEXT_AT]
    return row if key is None else (*row[:_CONTEXT_AT], key_bytes(key), *row[_CONTEXT_AT + 1 :])


def _read_row(row: dict[str, Any]) -> dict[str, Any]:
    if row.get("context") is not None:
        row["context"] = key_text(row["context"])
    return row


_Method = TypeVar("_Method", bound=Callable[..., Any])


def _reads(method: _Method) -> _Method:
    """A read: a Postgres error drops this thread's connection and becomes TraceStoreUnavailable."""

    @functools.wraps(method)
    def read(self: PostgresTraceStore, *args: Any, **kwargs: Any) -> Any:
        try:
            return method(self, *args, **kwargs)
        except psycopg.Error as exc:
            self._drop_reader()
            raise TraceStoreUnavailable(self._scrub(f"trace store {self.display_url} cannot be read: {describe_error(exc)}")) from exc

    return cast(_Method, read)


class _Job:
    __slots__ = ("records", "done")

    def __init__(self, records: Sequence[TraceRecord], done: Future) -> None:
        self.records = records
        self.done = done


class PostgresTraceStore(TraceBackend):
    def __init__(self, url: str, settings: Settings, *, health: StoreHealth | None = None) -> None:
        self.url = url
        self.display_url = redact_url(url)
        self._password = urlsplit(url).password
        self.max_rows = settings.trace_max_rows
        self.max_age_s = settings.trace_max_age_s
        self.retry_s = settings.store_retry_s
        self.timeout_s = settings.store_timeout_s
        self.backlog_max = settings.trace_backlog_max_records
        self.health = health or StoreHealth("traces")
        self.lost = 0  # traces dropped from a full backlog since start
        self._probe_id = f"{socket.gethostname()}-{os.getpid()}"
        self._local = threading.local()
        self._readers: list[psycopg.Connection] = []
        self._readers_lock = threading.Lock()
        self._schema_lock = threading.Lock()
        self._schema_ready = False
        self._ensure_schema()  # when it fails, the planner still starts: the writer tries again
        self._pending = 0
        self._pending_lock = threading.Lock()
        self._backlog: list[tuple[Any, ...]] = []  # rows kept while Postgres is down, oldest first
        self._backlog_contexts: dict[str, tuple[str, float, bytes]] = {}
        self._contexts_dropped = threading.Event()
        self._queue: queue.SimpleQueue[_Job | None] = queue.SimpleQueue()
        self._closed = False
        self._writer = threading.Thread(target=self._write_loop, name="trace-writer-pg", daemon=True)
        self._writer.start()

    # --- connections ------------------------------------------------------------------------
    def _scrub(self, text: str) -> str:
        return text.replace(self._password, "***") if self._password else text

    def _connect(self, statement_timeout_s: float) -> psycopg.Connection:
        # Timeouts on both sides: connect_timeout for a host that does not answer, the server's
        # statement and lock timeouts for a slow or locked table, tcp_user_timeout for a server
        # that stopped answering mid-query.
        ms = max(1, int(statement_timeout_s * 1000))
        return psycopg.connect(
            self.url,
            autocommit=True,
            connect_timeout=max(2, int(self.timeout_s + 0.999)),
            options=f"-c statement_timeout={ms} -c lock_timeout={ms}",
            tcp_user_timeout=max(1000, ms * 2),
            application_name="lgrl-planner",
        )

    def _write_timeout_s(self) -> float:
        # A batch of thousands of rows takes longer than one lookup: a few timeouts' worth.
        return max(2.0, 5 * self.timeout_s)

    def _ensure_schema(self) -> str | None:
        with self._schema_lock:
            if self._schema_ready:
                return None
            try:
                with self._connect(max(5.0, self._write_timeout_s())) as conn, conn.transaction():
                    conn.execute("SELECT pg_advisory_xact_lock(%s)", (_SCHEMA_LOCK,))
                    conn.execute(_SCHEMA)
                    conn.execute("INSERT INTO lgrl_schema (id, version) VALUES (1, %s) ON CONFLICT (id) DO NOTHING", (SCHEMA_VERSION,))
                    found = conn.execute("SELECT version FROM lgrl_schema WHERE id = 1").fetchone()
                if found is not None and found[0] > SCHEMA_VERSION:
                    failure = f"schema version {found[0]} is newer than this planner's {SCHEMA_VERSION}: upgrade the planner"
                    self.health.failed("open", failure)
                    return failure
            except psycopg.Error as exc:
                failure = self._scrub(describe_error(exc))
                self.health.failed("open", failure)
                return failure
            self._schema_ready = True
        self.health.succeeded()
        return None

    def _reader(self) -> psycopg.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None or conn.closed:
            failure = None if self._schema_ready else self._ensure_schema()
            if failure is not None:
                raise TraceStoreUnavailable(f"trace store {self.display_url} cannot be opened: {failure}")
            conn = self._connect(self._write_timeout_s())
            conn.row_factory = dict_row  # type: ignore[assignment]
            self._local.conn = conn
            with self._readers_lock:
                self._readers.append(conn)
        return conn

    def _drop_reader(self) -> None:
        conn = getattr(self._local, "conn", None)
        self._local.conn = None
        if conn is not None:
            with contextlib.suppress(psycopg.Error):
                conn.close()

    # --- writes -----------------------------------------------------------------------------
    def add(self, records: Sequence[TraceRecord]) -> Future:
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
        return self._pending

    @property
    def backlog(self) -> int:
        """Traces kept in memory for a Postgres that was down: written with the next commit."""
        return len(self._backlog)

    def flush(self, timeout_s: float = 30.0) -> None:
        if not self._closed:
            self.add([]).exception(timeout=timeout_s)

    def _write_loop(self) -> None:
        conn: psycopg.Connection | None = None
        known = KnownContexts()
        next_try = 0.0
        while True:
            try:
                job = self._queue.get(timeout=self.retry_s if self._backlog else None)
            except queue.Empty:
                job = _Job([], Future())  # nothing new: time to try the backlog again
            if job is None:
                break
            jobs, stop = [job], False
            while True:
                try:
                    more = self._queue.get_nowait()
                except queue.Empty:
                    break
                if more is None:
                    stop = True
                    break
                jobs.append(more)
            now = time.time()
            rows: list[tuple[Any, ...]] = []
            contexts: dict[str, tuple[str, float, bytes]] = {}
            written: list[_Job] = []
            if self._contexts_dropped.is_set():
                self._contexts_dropped.clear()
                known.forget()
            for j in jobs:
                try:
                    job_rows = [r.row() for r in j.records]
                    for r in j.records:
                        if r.shares_context and r.cache_key not in contexts and known.needed(cast(str, r.cache_key), now):
                            key, body = cast(tuple[str, bytes], r.context())
                            contexts[key] = (key, now, body)
                except (TypeError, ValueError) as exc:  # a record that is not JSON: fail its own job only
                    log.error("trace records not written: %s", exc)
                    j.done.set_exception(exc)
                    continue
                rows.extend(job_rows)
                written.append(j)
            error: TraceStoreUnavailable | None = None
            if rows or self._backlog:
                all_rows = self._backlog + rows
                all_contexts = {**self._backlog_contexts, **contexts}
                if time.monotonic() < next_try:  # failed a moment ago: do not hammer a down server
                    error = TraceStoreUnavailable(f"trace store {self.display_url} is down; traces kept in memory")
                else:
                    conn, error = self._commit(conn, all_rows, all_contexts)
                if error is None:
                    known.stored(list(all_contexts), now)
                    if self._backlog:
                        log.info("trace store %s: %d traces kept in memory are written", self.display_url, len(self._backlog))
                    self._backlog, self._backlog_contexts = [], {}
                else:
                    next_try = time.monotonic() + self.retry_s
                    self._keep(all_rows, all_contexts)
            for j in written:
                if error is None:
                    j.done.set_result(len(j.records))
                else:
                    j.done.set_exception(error)
            with self._pending_lock:
                self._pending -= sum(len(j.records) for j in jobs)
            if stop:
                break
        if conn is not None:
            with contextlib.suppress(psycopg.Error):
                conn.close()

    def _keep(self, rows: list[tuple[Any, ...]], contexts: dict[str, tuple[str, float, bytes]]) -> None:
        """Keep rows for the next commit, the newest `backlog_max`; the rest are counted as lost."""
        over = len(rows) - self.backlog_max
        if over > 0:
            self.lost += over
            self.health.failed("backlog", f"{self.backlog_max} traces already kept in memory", records=over)
            rows = rows[over:]
        keys = {row[_COLUMNS.index("context")] for row in rows}
        self._backlog = rows
        self._backlog_contexts = {k: v for k, v in contexts.items() if k in keys}

    def _commit(
        self, conn: psycopg.Connection | None, rows: list[tuple[Any, ...]], contexts: dict[str, tuple[str, float, bytes]]
    ) -> tuple[psycopg.Connection | None, TraceStoreUnavailable | None]:
        try:
            if conn is None or conn.closed:
                failure = self._ensure_schema()
                if failure is not None:
                    return None, TraceStoreUnavailable(f"trace store {self.display_url} cannot be opened: {failure}")
                conn = self._connect(self._write_timeout_s())
            id_at = _COLUMNS.index("id")
            with conn.transaction():
                with conn.cursor() as cur:
                    if contexts:
                        cur.executemany(_CONTEXT, [(key_bytes(k), ts, body) for k, ts, body in (contexts[k] for k in sorted(contexts))])
                    cur.executemany(_INSERT, [_stored_row(r) for r in sorted(rows, key=lambda r: r[id_at])])
        except psycopg.Error as exc:  # down, restarted, slow past the timeout, deadlocked: all kept for later
            if conn is not None:
                with contextlib.suppress(psycopg.Error):
                    conn.close()
            reason = self._scrub(describe_error(exc))
            self.health.failed("write", f"{reason} ({len(rows)} traces kept in memory)")
            return None, TraceStoreUnavailable(f"trace store {self.display_url}: write failed: {reason}")
        self.health.succeeded()
        return conn, None

    def enforce_retention(self, now: float | None = None) -> int:
        now = time.time() if now is None else now
        dropped = 0
        try:
            conn = self._reader()
            if self.max_age_s is not None:
                dropped += conn.execute("DELETE FROM traces WHERE ts < %s", (now - self.max_age_s,)).rowcount
            if self.max_rows is not None:
                row = conn.execute("SELECT seq FROM traces ORDER BY seq DESC LIMIT 1 OFFSET %s", (self.max_rows,)).fetchone()
                if row is not None:
                    dropped += conn.execute("DELETE FROM traces WHERE seq <= %s", (row["seq"],)).rowcount
            if dropped:
                gone = conn.execute(
                    "DELETE FROM contexts c WHERE c.ts < %s AND NOT EXISTS (SELECT 1 FROM traces t WHERE t.context = c.key)",
                    (now - CONTEXT_MARGIN_S,),
                ).rowcount
                if gone:
                    self._contexts_dropped.set()
        except (psycopg.Error, TraceStoreUnavailable) as exc:  # logged once per kind; retention runs again later
            self._drop_reader()
            self.health.failed("retention", self._scrub(describe_error(exc)))
        if dropped:
            log.info("trace retention dropped %d decisions", dropped)
        return dropped

    # --- reads ------------------------------------------------------------------------------
    @_reads
    def get(self, trace_id: str) -> Trace | None:
        self.flush()
        row = self._reader().execute(_SELECT + " WHERE t.id = %s", (trace_id,)).fetchone()
        return None if row is None else row_to_trace(_read_row(dict(row)))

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
        self.flush()
        sql, args = page_query(_SELECT, "%s", run_id=run_id, episode_id=episode_id, backend=backend, cached=cached,
                               cursor=cursor, limit=limit)
        return page_of(self._reader().execute(sql, args).fetchall(), limit, lambda r: row_to_trace(_read_row(dict(r))))

    @_reads
    def runs(self) -> list[RunSummary]:
        self.flush()
        return [RunSummary(**r) for r in self._reader().execute(RUNS_SQL).fetchall()]

    @_reads
    def count(self) -> int:
        self.flush()
        return self._reader().execute("SELECT COUNT(*) AS n FROM traces").fetchone()["n"]

    def check(self) -> str | None:
        if self._closed or not self._writer.is_alive():
            return "trace writer is not running"
        try:
            conn = self._reader()
            with conn.transaction():
                # The probe's own, shorter timeout: /readyz must answer while the server is slow.
                conn.execute(f"SET LOCAL statement_timeout = {max(1, int(self.timeout_s * 1000))}")
                conn.execute("SELECT 1 FROM traces LIMIT 1").fetchall()
                conn.execute(
                    "INSERT INTO readiness_probe (id, ts) VALUES (%s, %s) ON CONFLICT (id) DO UPDATE SET ts = EXCLUDED.ts",
                    (self._probe_id, time.time()),
                )
        except TraceStoreUnavailable as exc:
            return str(exc)
        except psycopg.Error as exc:
            self._drop_reader()
            return self._scrub(f"trace store Postgres at {self.display_url} unusable: {describe_error(exc)}")
        if self._backlog:
            return f"trace store Postgres at {self.display_url}: {len(self._backlog)} traces kept in memory, not yet written"
        failure = self.health.reason()
        return None if failure is None else self._scrub(f"trace store Postgres at {self.display_url}: {failure}")

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._queue.put(None)
        self._writer.join(timeout=10)
        if self._backlog:
            log.warning("trace store %s: %d traces kept in memory were not written before shutdown", self.display_url, len(self._backlog))
        with self._readers_lock:
            for conn in self._readers:
                with contextlib.suppress(psycopg.Error):
                    conn.close()
