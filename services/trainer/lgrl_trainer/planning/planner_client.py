"""HttpPlanner: the trainer's Planner over the planner service's `POST /v1/plan/batch`.

One keep-alive httpx.Client per planner replica: `base_url` is one URL or several, comma-separated
(replicas that share one cache and one trace store, see docs/deployment.md). Requests are spread
over the replicas in turn; when one is unreachable (connection refused or reset, timeouts, 5xx)
the same request goes at once to the next, and the one that failed is left out for a while
(jittered exponential backoff per replica). A retried request keeps its request_id, so the shared
trace store records it once whichever replica answers. Only when every replica has failed does
the call wait (the same backoff), and it carries on once any is back, so a planner restart does
not kill a training run; after `outage_deadline_s` with no replica answering it raises
PlannerUnavailable, which says what to do. A 4xx is the caller's mistake and is raised at once
(PlannerRequestError), except 413, on which the chunk is split in two. A server that closes a
kept-alive connection just as a request goes out on it is asked again at once, not counted down.
No torch and no minigrid here.
"""

from __future__ import annotations

import logging
import random
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import httpx
from pydantic import ValidationError

from lgrl_shared.schemas import BatchPlanResponse, PlanError, PlanRequest, PlanResponse

log = logging.getLogger(__name__)

DEFAULT_MAX_BATCH = 1024  # lgrl_shared.schemas.BatchPlanRequest's bound


def rule_settings_differ(health: dict[str, Any], door_subgoals: str, approach: bool) -> str | None:
    """What a planner service's rule settings (its /readyz answer, HttpPlanner.health) lack for
    subgoals planned with `door_subgoals` and `approach`: None when they are the same, else a
    message that names the settings the service needs."""
    need = f"LGRL_PLANNER_RULE_DOOR_SUBGOALS={door_subgoals} LGRL_PLANNER_RULE_APPROACH_SUBGOALS={str(approach).lower()}"
    rules = health.get("rules")
    if not isinstance(rules, dict):
        return f"the service does not say which rule settings it plans with; these subgoals need {need}"
    if (rules.get("door_subgoals"), rules.get("approach_subgoals")) == (door_subgoals, approach):
        return None
    has = (f"LGRL_PLANNER_RULE_DOOR_SUBGOALS={rules.get('door_subgoals')} "
           f"LGRL_PLANNER_RULE_APPROACH_SUBGOALS={str(rules.get('approach_subgoals')).lower()}")
    return f"the service plans with {has}; these subgoals need {need}"


class PlannerUnavailable(RuntimeError):
    """The planner service stayed unreachable past the outage deadline."""


class PlannerRequestError(RuntimeError):
    """The planner refused a request (4xx): a bad token, a malformed request, a wrong URL."""

    def __init__(self, status: int, body: str) -> None:
        super().__init__(f"planner refused the request with HTTP {status}: {body[:500]}")
        self.status = status


class _Outage(Exception):
    """One failed attempt that is worth retrying."""


def parse_planner_urls(text: str) -> list[str]:
    """The replica URLs of a `--planner-url` value: one URL or several, comma-separated."""
    urls = [u.strip().rstrip("/") for u in text.split(",")]
    bad = [u for u in urls if not u.startswith(("http://", "https://")) or len(u) <= len("http://")]
    if not urls or bad:
        raise ValueError(f"planner URL(s) {text!r}: each must be http://HOST:PORT or https://..., comma-separated")
    return urls


@dataclass
class _Replica:
    url: str
    client: httpx.Client
    down_until: float = 0.0  # time.monotonic() before which this replica is not tried first
    failures: int = 0  # consecutive failed attempts: its backoff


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
        self.urls = parse_planner_urls(base_url)
        self.base_url = ",".join(self.urls)
        self.run_id = run_id
        self.backend = backend
        self.outage_deadline_s = outage_deadline_s
        self.backoff_base_s = backoff_base_s
        self.backoff_max_s = backoff_max_s
        self.max_batch = max_batch
        self._rng = random.Random(seed)
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._replicas = [
            _Replica(url, httpx.Client(
                base_url=url,
                headers=headers,
                timeout=httpx.Timeout(timeout_s, connect=min(5.0, timeout_s)),
                limits=httpx.Limits(max_keepalive_connections=4, keepalive_expiry=60.0),
            ))
            for url in self.urls
        ]
        self._next = self._rng.randrange(len(self._replicas))  # trainers sharing replicas start apart

    # --- Planner ----------------------------------------------------------------------------
    def plan_batch(self, requests: Sequence[PlanRequest]) -> list[PlanResponse | PlanError]:
        """One result per request, in order; items the planner rejects come back as PlanError."""
        requests = [self._stamp(r) for r in requests]
        results: list[PlanResponse | PlanError] = []
        for start in range(0, len(requests), self.max_batch):
            results.extend(self._send(requests[start : start + self.max_batch]))
        return results

    def health(self) -> dict[str, Any]:
        """The first replica's /readyz answer that comes, or {"status": "unreachable", "reason": ...}
        naming each replica's failure; never raises."""
        reasons = []
        for replica in self._replicas:
            try:
                return replica.client.get("/readyz", timeout=5.0).json()
            except (httpx.HTTPError, ValueError) as exc:
                reasons.append(f"{replica.url}: {type(exc).__name__}: {exc}")
        return {"status": "unreachable", "reason": "; ".join(reasons)}

    def close(self) -> None:
        for replica in self._replicas:
            replica.client.close()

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

    def _order(self) -> list[_Replica]:
        """Replicas to try for one request: from the next in turn (spreading the load), those not
        resting after a failure first."""
        n = len(self._replicas)
        start, self._next = self._next, (self._next + 1) % n
        turn = [self._replicas[(start + i) % n] for i in range(n)]
        now = time.monotonic()
        return [r for r in turn if r.down_until <= now] + [r for r in turn if r.down_until > now]

    def _post_until_reachable(self, path: str, body: bytes) -> httpx.Response:
        outage_start: float | None = None
        attempt = 0
        while True:
            errors: list[str] = []
            for replica in self._order():
                try:
                    response = self._post(replica, path, body)
                except _Outage as exc:
                    replica.failures += 1
                    rest = min(self.backoff_max_s, self.backoff_base_s * 2 ** (replica.failures - 1))
                    replica.down_until = time.monotonic() + rest * self._rng.uniform(0.5, 1.0)
                    errors.append(f"{replica.url}: {exc}")
                    if len(self._replicas) > 1:
                        log.warning("planner at %s unreachable (%s), trying the next replica", replica.url, exc)
                    continue
                if replica.failures:
                    log.info("planner at %s answers again", replica.url)
                    replica.failures, replica.down_until = 0, 0.0
                if outage_start is not None:
                    log.info("planner at %s is back after %.1fs", replica.url, time.monotonic() - outage_start)
                return response
            # Every replica failed this round: wait, then try them all again.
            now = time.monotonic()
            outage_start = now if outage_start is None else outage_start
            left = self.outage_deadline_s - (now - outage_start)
            last = "; ".join(errors)
            if left <= 0:
                raise PlannerUnavailable(
                    f"planner at {self.base_url} unreachable for {now - outage_start:.0f}s (last error: {last}); "
                    f"start it (lgrl-planner serve --host HOST --port PORT), check --planner-url, "
                    f"or allow a longer outage (outage_deadline_s={self.outage_deadline_s:g})"
                ) from None
            delay = min(self.backoff_max_s, self.backoff_base_s * 2**attempt) * self._rng.uniform(0.5, 1.0)
            delay = min(delay, left)
            log.warning("planner at %s unreachable (%s), retrying in %.1fs (deadline in %.0fs)", self.base_url, last, delay, left)
            time.sleep(delay)
            attempt += 1

    def _post(self, replica: _Replica, path: str, body: bytes) -> httpx.Response:
        headers = {"Content-Type": "application/json"}
        try:
            try:
                response = replica.client.post(path, content=body, headers=headers)
            except httpx.RemoteProtocolError:
                # The server closed a kept-alive connection as the request went out on it (its
                # keep-alive timeout ran out): not an outage. Once more at once, on a new
                # connection; the request_id makes a repeat harmless.
                log.debug("planner at %s closed a kept-alive connection; sending again", replica.url)
                response = replica.client.post(path, content=body, headers=headers)
        except httpx.TransportError as exc:  # refused, reset, timed out, protocol broken
            raise _Outage(f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__) from exc
        if response.status_code >= 500:
            raise _Outage(f"HTTP {response.status_code}: {response.text[:200]}")
        return response


def warn_if_service_rules_differ(url: str, door_subgoals: str, approach: bool, whose: str) -> None:
    """Log a warning when the planner service at `url` plans with other rule settings than the
    subgoals `whose` settings name (the service's own settings decide what it answers). Says
    nothing when they match or when the service cannot be reached (the run reports that)."""
    with HttpPlanner(url) as planner:
        health = planner.health()
    if health.get("status") == "unreachable":
        return
    differ = rule_settings_differ(health, door_subgoals, approach)
    if differ:
        log.warning("planner at %s: %s (%s)", url, differ, whose)
