"""Prometheus metrics of the planner, on a registry of its own (one per app, so tests that build
several apps in one process do not collide).

Names are `lgrl_planner_*`. With several --workers, `lgrl-planner serve` points
prometheus_client's multiprocess mode at a folder (`PROMETHEUS_MULTIPROC_DIR`, default
`<data-dir>/metrics`): every worker writes its counts there, and `/metrics`, whichever worker
answers it, sums them over all workers.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Histogram, generate_latest, multiprocess
from prometheus_client.exposition import CONTENT_TYPE_LATEST

MULTIPROC_ENV = "PROMETHEUS_MULTIPROC_DIR"


def prepare_multiprocess_dir(default: Path) -> Path:
    """The folder the workers' counts go to (`PROMETHEUS_MULTIPROC_DIR` if set, else `default`),
    created and emptied of an earlier serve's counts, and set in the environment the workers
    inherit. Call before the workers start: prometheus_client reads it when it is imported."""
    folder = Path(os.environ.get(MULTIPROC_ENV) or default)
    folder.mkdir(parents=True, exist_ok=True)
    for stale in folder.glob("*.db"):
        stale.unlink()
    os.environ[MULTIPROC_ENV] = str(folder)
    return folder

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)


@dataclass
class Metrics:
    registry: CollectorRegistry
    requests: Counter
    latency: Histogram
    decisions: Counter
    cache_hits: Counter
    cache_misses: Counter
    backend_calls: Counter
    backend_errors: Counter
    retries: Counter
    fallbacks: Counter
    invalid_answers: Counter
    tokens: Counter
    errors: Counter
    no_plan: Counter
    store_write_failures: Counter

    content_type: str = CONTENT_TYPE_LATEST

    @classmethod
    def create(cls) -> Metrics:
        r = CollectorRegistry(auto_describe=True)
        p = "lgrl_planner_"
        return cls(
            registry=r,
            requests=Counter(p + "http_requests", "HTTP requests by route and status", ["route", "method", "status"], registry=r),
            latency=Histogram(p + "http_request_seconds", "HTTP request latency by route", ["route"], buckets=LATENCY_BUCKETS, registry=r),
            decisions=Counter(p + "decisions", "decisions answered, by backend and cache hit", ["backend", "cached"], registry=r),
            cache_hits=Counter(p + "cache_hits", "answers served from the cache", registry=r),
            cache_misses=Counter(p + "cache_misses", "cache lookups that found nothing", registry=r),
            backend_calls=Counter(p + "backend_calls", "calls of the backend chain, by the backend that answered", ["backend"], registry=r),
            backend_errors=Counter(p + "backend_errors", "decisions where no backend gave a usable answer", registry=r),
            retries=Counter(p + "backend_retries", "retries inside backends (429, 5xx, timeouts, re-asks)", registry=r),
            fallbacks=Counter(p + "backend_fallbacks", "times the chain moved on to its next backend", registry=r),
            invalid_answers=Counter(p + "invalid_answers", "answers that failed validation against the world", registry=r),
            tokens=Counter(p + "tokens", "LLM tokens, by kind", ["kind"], registry=r),
            errors=Counter(p + "errors", "error answers, by status", ["status"], registry=r),
            no_plan=Counter(p + "no_plan_answers", "error answers that say the world leaves no plan (counted in errors too; not faults)",
                            registry=r),
            store_write_failures=Counter(
                p + "store_write_failures", "records (answers, traces) a store could not write, by store", ["store"], registry=r
            ),
        )

    def __post_init__(self) -> None:
        self._children: dict[tuple[Any, ...], Any] = {}

    def child(self, metric: Counter, *labels: str) -> Any:
        """metric.labels(*labels), kept: labels() costs a lock and a dict walk, and the hot path
        counts several labelled metrics per decision."""
        found = self._children.get((metric, *labels))
        if found is None:
            found = self._children[(metric, *labels)] = metric.labels(*labels)
        return found

    def decision(self, backend: str, *, cached: bool) -> None:
        self.child(self.decisions, backend, "true" if cached else "false").inc()

    def render(self) -> bytes:
        if os.environ.get(MULTIPROC_ENV):
            merged = CollectorRegistry()
            multiprocess.MultiProcessCollector(merged)
            return generate_latest(merged)
        return generate_latest(self.registry)
