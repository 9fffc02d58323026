"""StoreHealth: how the writes of one store (the answer cache, the trace store) are going.

A store whose data dir is read-only or full keeps the planner answering: its failed writes are
counted here, and logged once per kind of failure rather than once per request (a full disk
would otherwise write a warning per decision, into a log that may sit on the same disk). The
first success after failures ends the failure state with one INFO line. /readyz reports the
last failure while it is recent: a store that failed within `window_s` and has not written
since is not ready, and one that sees no traffic becomes ready again once its own probe passes
and the failure has aged out, so readiness cannot pin itself off for want of traffic.
"""

from __future__ import annotations

import logging
import sqlite3
import threading
import time
from collections.abc import Callable

log = logging.getLogger(__name__)

DEFAULT_WINDOW_S = 30.0


def describe_error(exc: BaseException | str) -> str:
    """An error as one line: its type, its message and, for SQLite, the result code's name."""
    if isinstance(exc, str):
        return exc
    text = f"{type(exc).__name__}: {exc}"
    code = getattr(exc, "sqlite_errorname", None) if isinstance(exc, sqlite3.Error) else None
    return f"{text} ({code})" if code else text


class StoreHealth:
    """Failure state of one store's writes; thread-safe (the stores write from their own threads)."""

    def __init__(self, store: str, *, count: Callable[[float], None] | None = None, window_s: float = DEFAULT_WINDOW_S) -> None:
        self.store = store
        self.window_s = window_s
        self.failed_records = 0  # records (answers, traces) not stored since start
        self._count = count
        self._lock = threading.Lock()
        self._logged: set[str] = set()  # kinds of failure warned about since the last success
        self._lost_since_ok = 0
        self._reason: str | None = None
        self._failed_at = 0.0

    def failed(self, what: str, exc: BaseException | str, *, records: int = 0) -> None:
        """`what` ("open", "write", ...) failed with `exc`, losing `records` records."""
        reason = f"{what} failed: {describe_error(exc)}"
        with self._lock:
            self.failed_records += records
            self._lost_since_ok += records
            self._reason = reason
            self._failed_at = time.monotonic()
            new_kind = reason not in self._logged
            self._logged.add(reason)
        if records and self._count is not None:
            self._count(records)
        if new_kind:
            log.warning("%s store: %s; decisions are still answered, without this store meanwhile", self.store, reason)

    def succeeded(self) -> None:
        """A write went through: ends a failure state, with one INFO line."""
        if self._reason is None:  # the common case: no lock on the hot path
            return
        with self._lock:
            reason, lost = self._reason, self._lost_since_ok
            self._reason, self._lost_since_ok = None, 0
            self._logged.clear()
        if reason is not None:
            log.info("%s store: writes succeed again (%d records were not stored; last error: %s)", self.store, lost, reason)

    def reason(self) -> str | None:
        """The last failure, while it is in effect: no success since, and at most window_s old."""
        with self._lock:
            if self._reason is not None and time.monotonic() - self._failed_at <= self.window_s:
                return self._reason
        return None
