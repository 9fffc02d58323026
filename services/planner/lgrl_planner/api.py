"""The routes of planner API v1. Thin: parsing and status codes here, decisions in service.py.

The plan routes read the raw body and validate it with pydantic's JSON parser themselves: that is
the fast path, and it lets the batch route validate each item on its own, so one malformed item
gets its own PlanError instead of failing the whole batch with a 422. Their work is done by
`plan_body` and `plan_batch_body` (bytes in, status and JSON bytes out), which the FastAPI routes
here and the pure-ASGI PlanRoutes middleware (plan_routes.py, the way requests actually reach
them) share, so both give the same answers byte for byte.
"""

from __future__ import annotations

import asyncio
import json
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import JSONResponse, Response
from pydantic import ValidationError

from lgrl_shared.schemas import BatchPlanRequest, BatchPlanResponse, PlanError, PlanRequest, PlanResponse

from lgrl_planner.cache import CacheStats
from lgrl_planner.service import PlannerService, validation_error_detail
from lgrl_planner.traces import CursorError, RunSummary, Trace, TracePage

router = APIRouter()

MAX_TRACE_PAGE = 500


async def get_service(request: Request) -> PlannerService:
    # async: a plain `def` dependency would cost every request a hop through the thread pool
    return request.app.state.service


ServiceDep = Annotated[PlannerService, Depends(get_service)]


class ErrorBody(PlanError):
    """The body of every 4xx/5xx answer: what went wrong and, in `detail`, where."""


def error_response(status: int, error: str, detail: Any = None) -> JSONResponse:
    return JSONResponse({"error": error, "detail": detail, "status": status}, status_code=status)


def error_body(status: int, error: str, detail: Any = None) -> bytes:
    """The bytes error_response would send (JSONResponse's own encoding)."""
    content = {"error": error, "detail": detail, "status": status}
    return json.dumps(content, ensure_ascii=False, allow_nan=False, indent=None, separators=(",", ":")).encode("utf-8")


async def plan_body(service: PlannerService, body: bytes) -> tuple[int, bytes]:
    """POST /v1/plan: (status, JSON body) for a raw request body."""
    try:
        plan_request = PlanRequest.model_validate_json(body)
    except ValidationError as exc:
        return 422, error_body(422, "invalid plan request", validation_error_detail(exc))
    result = await service.plan(plan_request)
    if isinstance(result, PlanError):
        return result.status, error_body(result.status, result.error, result.detail)
    return 200, result.model_dump_json().encode()


def _batch_items(service: PlannerService, body: bytes) -> list[PlanRequest | PlanError] | tuple[int, bytes]:
    """The items of a batch body, each a PlanRequest or its own PlanError; or a 422 for the whole."""
    limit = service.settings.max_batch
    try:  # the common case, a valid batch, validates in one pass of pydantic-core
        whole = BatchPlanRequest.model_validate_json(body)
    except ValidationError:
        pass  # the item-by-item path below says what is wrong, and where
    else:
        if len(whole.requests) <= limit:
            return list(whole.requests)
    try:
        data = json.loads(body)
    except (ValueError, UnicodeDecodeError) as exc:
        return 422, error_body(422, "the body is not JSON", str(exc))
    items = data.get("requests") if isinstance(data, dict) else None
    if not isinstance(items, list) or (extra := set(data) - {"requests"}):
        detail = f"unknown fields {sorted(extra)}" if isinstance(items, list) else "the body must be {\"requests\": [PlanRequest, ...]}"
        return 422, error_body(422, "invalid batch request", detail)
    if not 1 <= len(items) <= limit:
        return 422, error_body(422, "invalid batch request", f"requests holds {len(items)} items; send 1 to {limit}")
    parsed: list[PlanRequest | PlanError] = []
    for i, item in enumerate(items):
        try:
            parsed.append(PlanRequest.model_validate(item))
        except ValidationError as exc:
            detail = [{**e, "loc": ["requests", i, *e["loc"]]} for e in validation_error_detail(exc)]
            parsed.append(PlanError(error=f"invalid plan request at requests[{i}]", detail=detail, status=422))
    return parsed


async def plan_batch_body(service: PlannerService, body: bytes) -> tuple[int, bytes]:
    """POST /v1/plan/batch: (status, JSON body) for a raw request body."""
    parsed = _batch_items(service, body)
    if isinstance(parsed, tuple):
        return parsed
    results = await service.plan_many(parsed)
    return 200, BatchPlanResponse(responses=results).model_dump_json().encode()


# The routes PlanRoutes serves without FastAPI's routing, by path (all POST).
PLAN_HANDLERS = {"/v1/plan": plan_body, "/v1/plan/batch": plan_batch_body}


def _json(model: Any, status: int = 200) -> Response:
    # pydantic's own serializer: faster than FastAPI's jsonable_encoder round trip
    return Response(model.model_dump_json(), status_code=status, media_type="application/json")


def _body_schema(model: type) -> dict[str, Any]:
    schema = model.model_json_schema(ref_template="#/components/schemas/{model}")
    schema.pop("$defs", None)
    return {"requestBody": {"required": True, "content": {"application/json": {"schema": schema}}}}


_ERRORS = {
    401: {"model": ErrorBody, "description": "missing or wrong bearer token (when tokens are set)"},
    413: {"model": ErrorBody, "description": "request body over the limit"},
    422: {"model": ErrorBody, "description": "malformed request; `detail` names the fields"},
}


@router.post(
    "/v1/plan",
    response_model=PlanResponse,
    responses={**_ERRORS, 502: {"model": ErrorBody, "description": "no valid answer"}, 503: {"model": ErrorBody}},
    openapi_extra=_body_schema(PlanRequest),
    summary="the next subgoal of one episode",
)
async def plan(request: Request, service: ServiceDep) -> Response:
    status, content = await plan_body(service, await request.body())
    return Response(content, status_code=status, media_type="application/json")


@router.post(
    "/v1/plan/batch",
    response_model=BatchPlanResponse,
    responses=_ERRORS,
    openapi_extra=_body_schema(BatchPlanRequest),
    summary="next subgoals of many episodes; one result per request, in order",
)
async def plan_batch(request: Request, service: ServiceDep) -> Response:
    status, content = await plan_batch_body(service, await request.body())
    return Response(content, status_code=status, media_type="application/json")


@router.get("/v1/runs", response_model=list[RunSummary], responses=_ERRORS, summary="runs seen, with decision counts")
def runs(service: ServiceDep) -> Response:
    data = service.traces.runs()
    return Response(json.dumps([r.model_dump() for r in data]), media_type="application/json")


@router.get("/v1/traces", response_model=TracePage, responses=_ERRORS, summary="decisions, newest first, filtered and paged")
def traces(
    service: ServiceDep,
    run_id: str | None = None,
    episode_id: str | None = None,
    backend: str | None = None,
    cached: bool | None = None,
    limit: Annotated[int, Query(ge=1, le=MAX_TRACE_PAGE)] = 50,
    cursor: Annotated[str | None, Query(max_length=64, description="next_cursor of the previous page")] = None,
) -> Response:
    try:
        page = service.traces.list(run_id=run_id, episode_id=episode_id, backend=backend, cached=cached, limit=limit, cursor=cursor)
    except CursorError as exc:
        return error_response(422, "invalid cursor", str(exc))
    return _json(page)


@router.get("/v1/traces/{trace_id}", response_model=Trace, responses={**_ERRORS, 404: {"model": ErrorBody}}, summary="one decision")
def trace(trace_id: str, service: ServiceDep) -> Response:
    found = service.traces.get(trace_id)
    if found is None:
        return error_response(404, "trace not found", f"no decision with id {trace_id[:64]!r} (it may have been dropped by retention)")
    return _json(found)


@router.get("/v1/cache/stats", response_model=CacheStats, responses=_ERRORS, summary="cache hits, misses, entries, size")
async def cache_stats(service: ServiceDep) -> Response:
    return _json(await service.cache.astats())


@router.get("/healthz", summary="the process is alive")
async def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get("/readyz", summary="cache and trace store usable", responses={503: {"description": "not ready, with the reasons"}})
async def readyz(service: ServiceDep) -> JSONResponse:
    # Both at once: a store that is down answers within its timeout, and the other is not kept waiting.
    cache, traces = await asyncio.gather(service.cache.acheck(), asyncio.to_thread(service.traces.check))
    checks = {"cache": cache or "ok", "traces": traces or "ok"}  # each store by name: "ok" or why not
    reasons = [r for r in (cache, traces) if r]
    if reasons:
        return JSONResponse({"status": "not ready", "reasons": reasons, "checks": checks}, status_code=503)
    rules = service.settings.rule_options()  # what a trainer's or eval's own rule settings must match
    return JSONResponse({"status": "ready", "backend": service.settings.backend, "checks": checks,
                         "rules": {"door_subgoals": rules.door_subgoals, "approach_subgoals": rules.approach}})


@router.get("/metrics", summary="Prometheus metrics", response_class=Response, responses=_ERRORS)
def metrics(service: ServiceDep) -> Response:
    return Response(service.metrics.render(), media_type=service.metrics.content_type)
