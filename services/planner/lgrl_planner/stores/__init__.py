"""The planner's stores: which answer cache and which trace store a planner process uses.

Picked by configuration, never imported by the caller: `LGRL_PLANNER_CACHE_URL=redis://...`
puts the answer cache in Redis (stores.redis_cache), `LGRL_PLANNER_TRACE_URL=postgresql://...`
the traces in Postgres (stores.postgres_traces); unset, the embedded defaults under the data
dir, diskcache (cache.py) and SQLite (traces.py), which need no server. The interfaces are in
stores.base. This package may import the planner's cache, traces and settings modules, and
they import only stores.base from it.
"""

from __future__ import annotations

from lgrl_planner.settings import Settings
from lgrl_planner.store_health import StoreHealth
from lgrl_planner.stores.base import AnswerStore, TraceBackend

REDIS_SCHEMES = ("redis", "rediss", "unix")
POSTGRES_SCHEMES = ("postgresql", "postgres")


class StoreURLError(ValueError):
    """A store URL whose scheme no backend serves."""


def _scheme(url: str) -> str:
    return url.partition("://")[0].lower()


def open_cache(settings: Settings, health: StoreHealth) -> AnswerStore:
    """The answer cache these settings name: Redis for a redis:// URL, else diskcache."""
    if settings.cache_url is None:
        from lgrl_planner.cache import AnswerCache

        return AnswerCache(
            settings.cache_dir,
            ttl_s=settings.cache_ttl_s,
            size_limit_bytes=settings.cache_size_limit_bytes,
            lease_s=settings.singleflight_lease_s,
            poll_s=settings.singleflight_poll_s,
            memory_entries=settings.cache_memory_entries,
            retry_s=settings.store_retry_s,
            health=health,
        )
    url = settings.cache_url.get_secret_value()
    if _scheme(url) not in REDIS_SCHEMES:
        raise StoreURLError(f"LGRL_PLANNER_CACHE_URL must be redis://HOST:PORT/DB (scheme {_scheme(url)!r} is not served)")
    from lgrl_planner.stores.redis_cache import RedisAnswerCache

    return RedisAnswerCache(url, settings, health=health)


def open_traces(settings: Settings, health: StoreHealth) -> TraceBackend:
    """The trace store these settings name: Postgres for a postgresql:// URL, else SQLite."""
    if settings.trace_url is None:
        from lgrl_planner.traces import TraceStore

        return TraceStore(settings.trace_db, max_rows=settings.trace_max_rows, max_age_s=settings.trace_max_age_s, health=health)
    url = settings.trace_url.get_secret_value()
    if _scheme(url) not in POSTGRES_SCHEMES:
        raise StoreURLError(f"LGRL_PLANNER_TRACE_URL must be postgresql://USER:PASS@HOST:PORT/DB (scheme {_scheme(url)!r} is not served)")
    from lgrl_planner.stores.postgres_traces import PostgresTraceStore

    return PostgresTraceStore(url, settings, health=health)


__all__ = ["AnswerStore", "TraceBackend", "StoreURLError", "open_cache", "open_traces"]
