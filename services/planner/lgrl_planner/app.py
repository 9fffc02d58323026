"""The FastAPI app: wiring of settings, cache, trace store, backend chain, metrics and routes.

`create_app(settings)` builds one app; with no argument it reads the settings from the
environment, which is how uvicorn's --workers processes build theirs (the CLI exports the flags
as LGRL_PLANNER_* variables before it starts them).
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import time
from collections.abc import AsyncIterator

from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from lgrl_planner import __doc__ as package_doc
from lgrl_planner import ui
from lgrl_planner.api import PLAN_HANDLERS, error_response, router
from lgrl_planner.metrics import Metrics
from lgrl_planner.plan_routes import PlanRoutes
from lgrl_planner.security import OPEN_PATHS, GuardMiddleware, install_redaction
from lgrl_planner.service import PlannerService
from lgrl_planner.settings import Settings, get_settings
from lgrl_planner.store_health import StoreHealth
from lgrl_planner.stores import TraceBackend, open_cache, open_traces
from lgrl_planner.traces import TraceStoreUnavailable

log = logging.getLogger(__name__)

LOG_FORMAT = "%(asctime)s %(levelname)s %(process)d %(name)s: %(message)s"


def configure_logging(settings: Settings) -> None:
    """Root logging once per process, and redaction of every secret the settings hold."""
    root = logging.getLogger()
    if not root.handlers:
        logging.basicConfig(level=settings.log_level.upper(), format=LOG_FORMAT)
    install_redaction(settings.secret_values())


class MetricsMiddleware:
    """Requests by route template and status, and their latency."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics
        # labels() takes a lock and walks a dict on every call: keep the children it returns
        self._counters: dict[tuple[str, str, int], Any] = {}
        self._histograms: dict[str, Any] = {}

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = 500

        async def send_status(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            route = scope.get("route")
            path = getattr(route, "path", None) or "unmatched"
            counter = self._counters.get((path, scope["method"], status))
            if counter is None:
                counter = self._counters[(path, scope["method"], status)] = self.metrics.requests.labels(path, scope["method"], str(status))
            counter.inc()
            histogram = self._histograms.get(path)
            if histogram is None:
                histogram = self._histograms[path] = self.metrics.latency.labels(path)
            histogram.observe(time.perf_counter() - t0)


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()
    configure_logging(settings)
    metrics = Metrics.create()

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # No mkdir of the data dir here: each store creates its part, and one that cannot (a
        # read-only or full disk) leaves the planner answering, unready, until it can.
        cache = open_cache(settings, _store_health("cache", metrics))
        traces = open_traces(settings, _store_health("traces", metrics))
        service = PlannerService(settings, cache, traces, metrics)
        app.state.service = service
        retention = asyncio.create_task(_retention_loop(traces, settings.trace_retention_interval_s))
        # What exists now (modules, the app, its schemas) lives as long as the process: keep it out
        # of the garbage collector's full collections, which visit every tracked object and would
        # otherwise stall requests for tens of milliseconds now and then.
        gc.collect()
        gc.freeze()
        log.info("planner ready: backend %s, fallbacks %s, cache %s, traces %s", settings.backend, settings.fallbacks,
                 type(cache).__name__, type(traces).__name__)
        try:
            yield
        finally:
            retention.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await retention
            await service.aclose()
            traces.close()
            await cache.aclose()
            log.info("planner stopped")

    app = FastAPI(
        title="LGRL planner",
        version="1",
        description=(package_doc or "") + " Subgoals for LLM-guided RL: rule-based or LLM backends, a cache and a trace of every decision.",
        lifespan=lifespan,
    )
    app.include_router(router)
    app.include_router(ui.router)  # the trace viewer at /ui

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        detail = [{"loc": list(e["loc"]), "msg": e["msg"], "type": e["type"]} for e in exc.errors()]
        return error_response(422, "invalid request", detail)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        response = error_response(exc.status_code, str(exc.detail), f"{request.method} {request.url.path}")
        response.headers.update(exc.headers or {})  # a 405's Allow header (RFC 9110), say
        return response

    @app.exception_handler(TraceStoreUnavailable)
    async def _no_traces(request: Request, exc: TraceStoreUnavailable) -> JSONResponse:
        return error_response(503, "trace store unavailable", str(exc))

    @app.exception_handler(Exception)
    async def _crash(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return error_response(500, "internal error", "the planner failed on this request; see its log")

    # Outermost first: metrics see every answer, the guard refuses before anything is parsed,
    # then the plan routes are answered without FastAPI's routing (plan_routes.py).
    # The trace viewer's page and its own files hold no data (its scripts call the API with a
    # token), so they load without one; every other path needs it.
    plan_routes = {r.path: r for r in router.routes if isinstance(r, APIRoute) and r.path in PLAN_HANDLERS and "POST" in r.methods}
    app.add_middleware(PlanRoutes, routes=plan_routes)
    viewer = {"/ui", "/ui/", *(f"/ui/static/{name}" for name in ui.STATIC_FILES)}
    app.add_middleware(
        GuardMiddleware,
        tokens=[t.get_secret_value() for t in settings.auth_tokens],
        max_body_bytes=settings.max_body_bytes,
        open_paths=OPEN_PATHS | viewer,
    )
    app.add_middleware(MetricsMiddleware, metrics=metrics)
    return app


def _store_health(store: str, metrics: Metrics) -> StoreHealth:
    return StoreHealth(store, count=metrics.child(metrics.store_write_failures, store).inc)


async def _retention_loop(traces: TraceBackend, interval_s: float) -> None:
    while True:
        try:
            await asyncio.to_thread(traces.enforce_retention)
        except Exception as exc:  # retention must never stop the service
            log.error("trace retention failed: %s", exc)
        await asyncio.sleep(interval_s)
