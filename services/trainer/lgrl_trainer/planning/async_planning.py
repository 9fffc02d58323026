"""Planner batches sent off the caller's thread: the collector and the evaluators keep stepping
envs while a far or slow planner answers.

`PlanPipe` runs `plan_batch` calls on worker threads, at most `max_in_flight` at once (one
batch per call, each with its caller's `tag`), and hands the finished ones back from `collect`.
Each worker builds its own Planner from the factory (an HttpPlanner holds one keep-alive
client and a backoff RNG, neither meant for several threads at once). A batch that fails
(PlannerUnavailable past the outage deadline, a 4xx) re-raises its exception in the caller's
`collect`, so the outage rules of the synchronous path hold unchanged.

The pipe measures each batch's round trip on its worker (not when the caller happens to look),
and keeps a moving mean of them: callers use it to tell a planner that answers within their
wait budget (loopback) from one that does not (another host, an LLM cache miss).

No torch and no minigrid here.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from lgrl_shared.schemas import PlanError, PlanRequest, PlanResponse

from lgrl_trainer.planning.interface import Planner

log = logging.getLogger(__name__)

RTT_SMOOTHING = 0.2  # weight of the newest round trip in the moving mean


@dataclass
class Finished:
    """One batch that came back: its tag, its requests, and one result per request in order."""

    tag: Any
    requests: list[PlanRequest]
    results: list[PlanResponse | PlanError]
    sent_at: float
    """time.monotonic() when the caller sent it."""
    rtt_s: float
    """its round trip, measured on the worker."""


@dataclass
class _Job:
    tag: Any
    requests: list[PlanRequest]
    sent_at: float


_STOP = object()


class PlanPipe:
    """`send` batches, `collect` the answers; see the module docstring."""

    def __init__(self, planner_factory: Callable[[], Planner], max_in_flight: int = 8) -> None:
        if max_in_flight < 1:
            raise ValueError(f"max_in_flight must be >= 1, got {max_in_flight}")
        self.max_in_flight = max_in_flight
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._done: queue.SimpleQueue = queue.SimpleQueue()
        self._in_flight: dict[int, _Job] = {}  # id(job) -> job, for the tags and the oldest's age
        self._error: BaseException | None = None
        self.rtt_mean_s = 0.0
        self.batches = 0
        self._threads = [
            threading.Thread(target=self._work, args=(planner_factory,), name=f"lgrl-plan-{k}", daemon=True)
            for k in range(max_in_flight)
        ]
        for t in self._threads:
            t.start()

    # -- caller side ---------------------------------------------------------------------------

    @property
    def in_flight(self) -> int:
        return len(self._in_flight)

    @property
    def ready(self) -> int:
        """Batches that have finished and wait to be collected."""
        return self._done.qsize()

    def can_send(self) -> bool:
        return len(self._in_flight) < self.max_in_flight

    def oldest_age_s(self) -> float:
        """How long the oldest batch in flight has been waiting (0 with none in flight)."""
        return time.monotonic() - min(j.sent_at for j in self._in_flight.values()) if self._in_flight else 0.0

    def send(self, requests: Sequence[PlanRequest], tag: Any = None) -> None:
        """Queue one batch; raises RuntimeError when `max_in_flight` batches are already out."""
        if not self.can_send():
            raise RuntimeError(f"{self.max_in_flight} planner batches already in flight; collect some first")
        job = _Job(tag, list(requests), time.monotonic())
        self._in_flight[id(job)] = job
        self._jobs.put(job)

    def collect(self, until: float | None = None, all_of: Callable[[Any], bool] | None = None) -> list[Finished]:
        """The batches finished so far. Waits until time.monotonic() >= `until` for more while a
        batch whose tag satisfies `all_of` is still in flight (every batch when `all_of` is None);
        `until=None` returns at once. Re-raises a worker's exception (PlannerUnavailable ...)."""
        out: list[Finished] = []
        while True:
            try:
                item = self._done.get_nowait()
            except queue.Empty:
                if until is None or not self._waiting_for(all_of):
                    break
                left = until - time.monotonic()
                if left <= 0:
                    break
                try:
                    item = self._done.get(timeout=min(left, 60.0))  # a queue timeout must be finite
                except queue.Empty:
                    continue
            out.append(self._take(item))
        return out

    def wait_any(self) -> list[Finished]:
        """Block until at least one batch in flight has finished (none in flight: return at once),
        then return every finished one."""
        if not self._in_flight:
            return []
        first = self._take(self._done.get())
        return [first, *self.collect()]

    def close(self) -> None:
        for _ in self._threads:
            self._jobs.put(_STOP)
        for t in self._threads:
            t.join(timeout=1.0)  # a worker stuck in a long retry is a daemon: it dies with the process

    # -- internals -------------------------------------------------------------------------------

    def _waiting_for(self, all_of: Callable[[Any], bool] | None) -> bool:
        if all_of is None:
            return bool(self._in_flight)
        return any(all_of(job.tag) for job in self._in_flight.values())

    def _take(self, item: tuple[_Job, list | BaseException, float]) -> Finished:
        job, results, rtt = item
        self._in_flight.pop(id(job), None)
        if isinstance(results, BaseException):
            raise results
        self.batches += 1
        self.rtt_mean_s = rtt if self.batches == 1 else (1 - RTT_SMOOTHING) * self.rtt_mean_s + RTT_SMOOTHING * rtt
        return Finished(job.tag, job.requests, results, job.sent_at, rtt)

    def _work(self, planner_factory: Callable[[], Planner]) -> None:
        planner: Planner | None = None
        try:
            while True:
                job = self._jobs.get()
                if job is _STOP:
                    return
                start = time.monotonic()
                try:
                    if planner is None:
                        planner = planner_factory()
                    result: list | BaseException = planner.plan_batch(job.requests)
                except BaseException as exc:  # noqa: BLE001 - handed to the caller, which re-raises it
                    result = exc
                self._done.put((job, result, time.monotonic() - start))
        finally:
            if planner is not None:
                planner.close()
