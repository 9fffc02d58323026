"""HttpPlanner: the trainer's Planner over the planner service's `POST /v1/plan/batch`.

One keep-alive httpx.Client per planner. When the service is unreachable (connection refused or
reset, timeouts, 5xx) the call waits with jittered exponential backoff and carries on once the
service is back, so a planner restart does not kill a training run; after `outage_deadline_s` of
outage it raises PlannerUnavailable, which says what to do. A 4xx is the caller's mistake and is
raised at once (PlannerRequestError), except 413, on which the chunk is split in two.
No torch and no minigrid here.
"""

from __future__ import annotations

import logging
import random
import time
from collections.abc import Sequence
from typing import Any

import httpx
from pydantic import ValidationError

from lgrl_shared.schemas import BatchPlanResponse, PlanError, PlanRequest, PlanResponse

log = logging.getLogger(__name__)

DEFAULT_MAX_BATCH = 1024  # lgrl_shared.schemas.BatchPlanRequest's bound


class PlannerUnavailable(RuntimeError):
    """The planner service stayed unreachable past the outage deadline."""


class PlannerRequestError(RuntimeError):
    """The planner refused a request (4xx): a bad token, a malformed request, a wrong URL."""

    def __init__(self, status: int, body: str) -> None:
        super().__init__(f"planner refused the request with HTTP {status}: {body[:500]}")
        self.status = status


class _Outage(Exception):
    """One failed attempt that is worth retrying."""


class HttpPlanner:
    def __init__(
        self,
        base_url: str,
        *,
        run_id: str | None = None,
        backend: str | None = None,
        token: str | None = None,
        timeout_s: float = 120.0,
        outage_deadline_s: float = 600.0,
        backoff_base_s: float = 0.25,
        backoff_max_s: float = 15.0,
        max_batch: int = DEFAULT_MAX_BATCH,
        seed: int | None = None,
    ) -> None:
        self.base_url = base_url.rstrip("/")
        self.run_id = run_id
        self.backend = backend
        self.outage_deadline_s = outage_deadline_s
        self.backoff_base_s = backoff_base_s
        self.backoff_max_s = backoff_max_s
        self.max_batch = max_batch
        self._rng = random.Random(seed)
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._client = httpx.Client(
            base_url=self.base_url,
            headers=headers,
            timeout=httpx.Timeout(timeout_s, connect=min(5.0, timeout_s)),
            limits=httpx.Limits(max_keepalive_connections=4, keepalive_expiry=60.0),
        )

    # --- Planner ----------------------------------------------------------------------------
    def plan_batch(self, requests: Sequence[PlanRequest]) -> list[PlanResponse | PlanError]:
        """One result per request, in order; items the planner rejects come back as PlanError."""
        requests = [self._stamp(r) for r in requests]
        results: list[PlanResponse | PlanError] = []
        for start in range(0, len(requests), self.max_batch):
            results.extend(self._send(requests[start : start + self.max_batch]))
        return results

    def health(self) -> dict[str, Any]:
        """The planner's /readyz answer, or {"status": "unreachable", "reason": ...}; never raises."""
        try:
            response = self._client.get("/readyz", timeout=5.0)
            return response.json()
        except (httpx.HTTPError, ValueError) as exc:
            return {"status": "unreachable", "reason": f"{type(exc).__name__}: {exc}"}

    def close(self) -> None:
        self._client.close()

    def __enter__(self) -> HttpPlanner:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- internals --------------------------------------------------------------------------
    def _stamp(self, request: PlanRequest) -> PlanRequest:
        update: dict[str, Any] = {}
        if self.run_id is not None and request.run_id != self.run_id:
            update["run_id"] = self.run_id
        if self.backend is not None and request.backend is None:
            update["backend"] = self.backend
        return request.model_copy(update=update) if update else request

    def _send(self, chunk: list[PlanRequest]) -> list[PlanResponse | PlanError]:
        body = b'{"requests":[' + b",".join(r.model_dump_json(exclude_none=True).encode() for r in chunk) + b"]}"
        response = self._post_until_reachable("/v1/plan/batch", body)
        if response.status_code == 413 and len(chunk) > 1:
            half = len(chunk) // 2
            return self._send(chunk[:half]) + self._send(chunk[half:])
        if response.status_code >= 400:
            raise PlannerRequestError(response.status_code, response.text)
        try:
            results = BatchPlanResponse.model_validate_json(response.content).responses
        except ValidationError as exc:
            raise PlannerRequestError(response.status_code, f"the answer is not a BatchPlanResponse: {exc}") from exc
        if len(results) != len(chunk):
            raise PlannerRequestError(response.status_code, f"{len(results)} results for {len(chunk)} requests")
        return results

    def _post_until_reachable(self, path: str, body: bytes) -> httpx.Response:
        outage_start: float | None = None
        attempt = 0
        while True:
            try:
                response = self._post(path, body)
            except _Outage as exc:
                now = time.monotonic()
                outage_start = now if outage_start is None else outage_start
                left = self.outage_deadline_s - (now - outage_start)
                if left <= 0:
                    raise PlannerUnavailable(
                        f"planner at {self.base_url} unreachable for {now - outage_start:.0f}s (last error: {exc}); "
                        f"start it (lgrl-planner serve --host HOST --port PORT), check --planner-url, "
                        f"or allow a longer outage (outage_deadline_s={self.outage_deadline_s:g})"
                    ) from None
                delay = min(self.backoff_max_s, self.backoff_base_s * 2**attempt) * self._rng.uniform(0.5, 1.0)
                delay = min(delay, left)
                log.warning("planner at %s unreachable (%s), retrying in %.1fs (deadline in %.0fs)", self.base_url, exc, delay, left)
                time.sleep(delay)
                attempt += 1
                continue
            if outage_start is not None:
                log.info("planner at %s is back after %.1fs", self.base_url, time.monotonic() - outage_start)
            return response

    def _post(self, path: str, body: bytes) -> httpx.Response:
        try:
            response = self._client.post(path, content=body, headers={"Content-Type": "application/json"})
        except httpx.TransportError as exc:  # refused, reset, timed out, protocol broken
            raise _Outage(f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__) from exc
        if response.status_code >= 500:
            raise _Outage(f"HTTP {response.status_code}: {response.text[:200]}")
        return response
