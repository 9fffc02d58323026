"""The decision pipeline: world -> description -> cache key -> (hit | backend chain -> validate)
-> trace.

A hit calls no backend. A miss goes through single-flight, so identical requests in flight at
once (in this process or, for chains that call a network, another --workers process) share one
chain call. The description and the cache key are computed once per distinct situation: a
bounded memo keyed by the world less its step counters and the history keeps them, since both
are pure functions of those (and of the chain), so an agent back in a known situation pays
neither describe() nor the key's hashing again. The chain's answer is checked against the
world with the subgoal grammar; only valid answers are cached. Every
decision, hit, miss or failure, is queued to the trace store as its answer goes out; reads of
the store wait for what was queued before them, so a trace id in a response can be read back.
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
import time
import uuid
from collections import OrderedDict
from collections.abc import Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

from pydantic import ValidationError

from lgrl_shared.describe import describe
from lgrl_shared.grammar import SubgoalParseError, parse_subgoal
from lgrl_shared.missions import UnsupportedMission, parse_mission, unsupported_detail
from lgrl_shared.schemas import NO_PLAN_ERROR, UNSUPPORTED_MISSION_ERROR, PlanError, PlanRequest, PlanResponse, Subgoal

from lgrl_planner.backends.base import BackendError
from lgrl_planner.backends.chain import BackendChain, ChainExhausted, build_chain
from lgrl_planner.cache import CachedAnswer, SingleFlightTimeout, cache_key, planned_world_json, world_json
from lgrl_planner.metrics import Metrics
from lgrl_planner.prompts import PROMPT_VERSION
from lgrl_planner.settings import BACKEND_NAMES, Settings
from lgrl_planner.security import RedactingFilter
from lgrl_planner.stores.base import AnswerStore, TraceBackend
from lgrl_planner.traces import RawJSON, TraceRecord, TraceStoreUnavailable

log = logging.getLogger(__name__)


class _Prepared:
    """A bounded LRU of (description, cache key) by (backend, world less step counters, history)."""

    def __init__(self, max_entries: int) -> None:
        self.max_entries = max_entries
        self._entries: OrderedDict[tuple[Any, ...], tuple[str, str]] = OrderedDict()

    @staticmethod
    def memo_key(backend: str, planned_world: str, history: Sequence[Subgoal]) -> tuple[Any, ...]:
        # Tuples of strings only: the garbage collector stops tracking those (see cache._Entry).
        return (backend, planned_world, tuple((h.verb, h.object.type, h.object.color, h.text) for h in history))

    def get(self, memo_key: tuple[Any, ...]) -> tuple[str, str] | None:
        found = self._entries.get(memo_key)
        if found is not None:
            self._entries.move_to_end(memo_key)
        return found

    def put(self, memo_key: tuple[Any, ...], value: tuple[str, str]) -> None:
        if self.max_entries <= 0:
            return
        self._entries[memo_key] = value
        if len(self._entries) > self.max_entries:
            self._entries.popitem(last=False)


@dataclass
class _Item:
    """One request on its way through the pipeline."""

    request: PlanRequest
    t0: float
    world: str  # canonical JSON of request.world
    description: str
    chain: BackendChain
    key: str
    planned_world: str  # canonical JSON of request.world less its step counters: the trace's shared context


class PlannerService:
    def __init__(self, settings: Settings, cache: AnswerStore, traces: TraceBackend, metrics: Metrics) -> None:
        self.settings = settings
        self.cache = cache
        self.traces = traces
        self.metrics = metrics
        self._chains: dict[str, BackendChain] = {settings.backend: build_chain(settings)}
        self._identities: dict[str, dict[str, Any]] = {}
        # (description, key) pairs, a few KB each: bounded like the answers kept in memory.
        self._prepared = _Prepared(settings.cache_memory_entries)
        secrets = settings.secret_values()
        # Traces keep what an LLM's API answered, which may quote the key it was sent.
        self._redact = RedactingFilter(secrets).redact if secrets else None

    # --- chains -----------------------------------------------------------------------------
    def chain_for(self, backend: str | None) -> BackendChain:
        """The configured chain, or the chain headed by the backend a request asks for."""
        name = backend or self.settings.backend
        chain = self._chains.get(name)
        if chain is None:
            if name not in BACKEND_NAMES:
                raise ValueError(f"unknown backend {name!r}; choose one of {', '.join(BACKEND_NAMES)}")
            chain = build_chain(self.settings, override=name)
            self._chains[name] = chain
        return chain

    def identity(self, name: str, chain: BackendChain) -> dict[str, Any]:
        identity = self._identities.get(name)
        if identity is None:
            identity = {"prompt_version": PROMPT_VERSION, **chain.cache_identity()}
            self._identities[name] = identity
        return identity

    async def aclose(self) -> None:
        for chain in self._chains.values():
            await chain.aclose()

    # --- the pipeline -----------------------------------------------------------------------
    async def plan(self, request: PlanRequest) -> PlanResponse | PlanError:
        return (await self.plan_many([request]))[0]

    async def plan_many(self, requests: Sequence[PlanRequest | PlanError]) -> list[PlanResponse | PlanError]:
        """One result per request, in order. A PlanError in the input (an item that did not
        validate) passes through as it is; hits are answered inline, misses concurrently."""
        results: list[PlanResponse | PlanError | None] = [None] * len(requests)
        records: list[TraceRecord] = []
        misses: list[tuple[int, _Item]] = []
        prepared: list[tuple[int, _Item]] = []
        for i, request in enumerate(requests):
            if isinstance(request, PlanError):
                results[i] = request
                continue
            refused = self._refusal(request)
            if refused is not None:
                results[i], record = refused
                records.append(record)
                continue
            item = self._prepare(request)
            if isinstance(item, PlanError):
                results[i] = item
                continue
            prepared.append((i, item))
        # One lookup for the whole batch: a networked cache answers it in one round trip.
        found = await self.cache.lookup([item.key for _, item in prepared]) if prepared else []
        for (i, item), hit in zip(prepared, found):
            if hit is None:
                self.metrics.cache_misses.inc()
                misses.append((i, item))
                continue
            self.metrics.cache_hits.inc()
            results[i], record = self._reuse(item, hit)
            records.append(record)
        if misses:
            decided = await asyncio.gather(*(self._decide(item) for _, item in misses))
            for (i, _), (result, record) in zip(misses, decided):
                results[i] = result
                records.append(record)
        if records:
            written = self._write(records)
            if self.traces.pending > self.settings.trace_queue_max_records:
                # Backpressure: past the bound, answers wait for their traces' commit, so an
                # overloaded planner slows down instead of queueing traces (memory) without end.
                await asyncio.wait([asyncio.wrap_future(written)])
        for result in results:
            if isinstance(result, PlanError):
                self.metrics.child(self.metrics.errors, str(result.status)).inc()
                if result.error == NO_PLAN_ERROR:
                    self.metrics.no_plan.inc()
        return results  # type: ignore[return-value]  # every slot is filled above

    def _refusal(self, request: PlanRequest) -> tuple[PlanError, TraceRecord] | None:
        """A mission the grammar cannot read: 422 unsupported_mission before any backend or cache
        (the same mission always gets the same answer, so there is nothing to decide and nothing
        for a client to retry), traced like any failed decision. None for a readable mission."""
        try:
            parse_mission(request.world.mission)  # cached per mission text
        except UnsupportedMission as exc:
            # No chain and no cache key: the refusal is made before either is chosen.
            planned = planned_world_json(request.world)
            # Its own context key (no cache key exists for a refused mission): refusals of other
            # worlds must not share one trace context.
            key = hashlib.sha256(("refused\0" + planned).encode()).hexdigest()
            item = _Item(request, time.perf_counter(), world_json(request.world), describe(request.world), None, key, planned)  # type: ignore[arg-type]
            _, record = self._failure(item, 422, UNSUPPORTED_MISSION_ERROR, exc.reason)
            return PlanError(error=UNSUPPORTED_MISSION_ERROR, detail=unsupported_detail(exc), status=422), record
        return None

    def _prepare(self, request: PlanRequest) -> _Item | PlanError:
        t0 = time.perf_counter()
        try:
            chain = self.chain_for(request.backend)
        except (ValueError, BackendError) as exc:
            return PlanError(error="unknown or unusable backend", detail=str(exc), status=422)
        name = request.backend or self.settings.backend
        planned = planned_world_json(request.world)
        memo_key = _Prepared.memo_key(name, planned, request.history)
        prepared = self._prepared.get(memo_key)
        if prepared is None:
            description = describe(request.world)
            key = cache_key(self.identity(name, chain), request.world, description, request.history, planned_world=planned)
            prepared = (description, key)
            self._prepared.put(memo_key, prepared)
        description, key = prepared
        return _Item(request, t0, world_json(request.world), description, chain, key, planned)

    def _reuse(self, item: _Item, hit: CachedAnswer) -> tuple[PlanResponse, TraceRecord]:
        """Answer from a cached (or another caller's) decision: no backend is called."""
        trace_id = _trace_id(item.request)
        latency_ms = (time.perf_counter() - item.t0) * 1000.0
        # The trace takes the cached answer's JSON text as it is (the memory tier keeps that text);
        # the response takes its models, which pydantic accepts without validating them again.
        response = PlanResponse(
            subgoal=hit.subgoal_model, plan=list(hit.plan_models), backend=hit.backend, cached=True, trace_id=trace_id, latency_ms=latency_ms
        )
        self.metrics.decision(hit.backend, cached=True)
        record = self._record(item, trace_id, latency_ms, backend=hit.backend, cached=True, valid=True)
        record.model = hit.model
        record.subgoal = hit.subgoal["text"]
        record.parsed_subgoal = RawJSON(hit.subgoal_json)
        record.plan = RawJSON(hit.plan_json)
        record.source_trace_id = hit.trace_id
        return response, record

    async def _decide(self, item: _Item) -> tuple[PlanResponse | PlanError, TraceRecord]:
        # An identical request decided since this one missed (an earlier item of the same batch,
        # when the chain answered without suspending) is shared as single-flight would share it.
        recent = self.cache.recent(item.key)
        if recent is not None:
            return self._reuse(item, recent)
        own: list[tuple[PlanResponse | PlanError, TraceRecord]] = []
        # A local chain (the rule backends) decides faster than a cross-process lease costs, so it
        # skips the lease and hands its answers to the cache's background disk writer.
        local = item.chain.is_local

        async def compute() -> CachedAnswer | None:
            result, record, answer = await self._call_chain(item)
            own.append((result, record))
            # A fallback's answer is shared with callers waiting now, but not cached: the key is
            # the primary backend's, and a passing outage must not pin the fallback's answer.
            if answer is not None and answer.backend == item.chain.primary.name:
                await self.cache.store(item.key, answer, durable=not local)
            return answer

        deadline = time.monotonic() + self.settings.total_deadline_s
        try:
            shared, _ = await self.cache.single_flight(item.key, compute, deadline=deadline, across_processes=not local)
        except SingleFlightTimeout as exc:
            return self._failure(item, 503, "planner busy", str(exc))
        if own:
            return own[-1]
        if shared is None:  # cannot happen: without an own call, single_flight returns a shared answer
            return self._failure(item, 503, "planner busy", "no answer was shared and none was computed")
        return self._reuse(item, shared)

    async def _call_chain(self, item: _Item) -> tuple[PlanResponse | PlanError, TraceRecord, CachedAnswer | None]:
        request = item.request
        try:
            result = await item.chain.plan(request.world, request.history, item.description)
        except BackendError as exc:
            self.metrics.backend_errors.inc()
            what = NO_PLAN_ERROR if isinstance(exc, ChainExhausted) and exc.no_plan else "no backend could answer"
            error, record = self._failure(item, 503 if exc.retryable else 502, what, str(exc))
            record.errors = list(exc.errors) if isinstance(exc, ChainExhausted) else [str(exc)]
            if isinstance(exc, ChainExhausted):
                record.fallbacks = [f.backend for f in exc.fallbacks]
                record.attempts = list(exc.attempts)
            return error, record, None
        answer = result.answer
        self.metrics.child(self.metrics.backend_calls, answer.backend).inc()
        self.metrics.retries.inc(result.retries)
        self.metrics.fallbacks.inc(len(result.fallbacks))
        self.metrics.child(self.metrics.tokens, "prompt").inc(result.prompt_tokens)
        self.metrics.child(self.metrics.tokens, "completion").inc(result.completion_tokens)

        trace_id = _trace_id(item.request)
        validation, subgoal, plan = self._validate(request, answer.subgoal, answer.plan)
        latency_ms = (time.perf_counter() - item.t0) * 1000.0
        record = self._record(item, trace_id, latency_ms, backend=answer.backend, cached=False, valid=validation == "ok")
        record.model = answer.model
        record.prompt = answer.prompt
        record.raw_completion = answer.raw_completion
        record.reasoning = answer.reasoning
        record.subgoal = answer.subgoal.text
        record.parsed_subgoal = subgoal.model_dump(mode="json") if subgoal else None
        record.plan = [s.model_dump(mode="json") for s in plan]
        record.validation = validation
        record.prompt_tokens = result.prompt_tokens
        record.completion_tokens = result.completion_tokens
        record.retries = result.retries
        record.errors = [*(f"{f.backend}: {f.error}" for f in result.fallbacks), *answer.errors]
        record.fallbacks = [f.backend for f in result.fallbacks]
        record.attempts = list(result.attempts)
        if subgoal is None:
            self.metrics.invalid_answers.inc()
            record.errors.append(validation)
            error = PlanError(error="the backend's subgoal does not fit the world", detail=validation, status=502)
            return error, record, None
        self.metrics.decision(answer.backend, cached=False)
        response = PlanResponse(
            subgoal=subgoal, plan=plan, backend=answer.backend, cached=False, trace_id=trace_id, latency_ms=latency_ms
        )
        shared = CachedAnswer(
            subgoal=record.parsed_subgoal, plan=record.plan, backend=answer.backend, model=answer.model, trace_id=trace_id
        )
        return response, record, shared

    @staticmethod
    def _validate(request: PlanRequest, subgoal: Subgoal, plan: list[Subgoal]) -> tuple[str, Subgoal | None, list[Subgoal]]:
        """("ok", canonical subgoal, plan starting with it) or (reason, None, plan as given)."""
        try:
            parsed = parse_subgoal(subgoal.text, request.world)
        except SubgoalParseError as exc:
            return exc.reason, None, list(plan)
        if parsed.verb != subgoal.verb or parsed.object != subgoal.object:
            reason = f"the text {subgoal.text!r} reads as {parsed.text!r}, not as the {subgoal.verb} {subgoal.object.type} the backend named"
            return reason, None, list(plan)
        rest = plan[1:] if plan and plan[0].verb == subgoal.verb and plan[0].object == subgoal.object else list(plan)
        return "ok", parsed, [parsed, *rest]

    def _failure(self, item: _Item, status: int, error: str, detail: str) -> tuple[PlanError, TraceRecord]:
        latency_ms = (time.perf_counter() - item.t0) * 1000.0
        record = self._record(item, _trace_id(item.request), latency_ms, backend=item.request.backend or self.settings.backend, cached=False, valid=False)
        record.validation = error
        record.errors = [detail]
        # "no plan" is an answer about the world (the agent destroyed the box), traced and counted
        # in /metrics; a training run gets thousands, which at WARNING would bury real faults.
        level = logging.INFO if error in (NO_PLAN_ERROR, UNSUPPORTED_MISSION_ERROR) else logging.WARNING
        log.log(level, "decision for run %s episode %s failed: %s: %s", item.request.run_id, item.request.episode_id, error, detail)
        return PlanError(error=error, detail=detail, status=status), record

    def _record(self, item: _Item, trace_id: str, latency_ms: float, *, backend: str, cached: bool, valid: bool) -> TraceRecord:
        request = item.request
        return TraceRecord(
            id=trace_id,
            ts=time.time(),
            run_id=request.run_id,
            episode_id=request.episode_id,
            env_id=request.world.env_id,
            step=request.world.step,
            backend=backend,
            cached=cached,
            valid=valid,
            latency_ms=latency_ms,
            world=item.world,
            description=item.description,
            # A refused mission never reached a backend (no chain): it has no prompt version.
            prompt_version=(self.identity(request.backend or self.settings.backend, item.chain)["prompt_version"]
                            if item.chain is not None else None),
            cache_key=item.key,
            request_id=request.request_id,
            planned_world=item.planned_world,
            max_steps=request.world.max_steps,
        )

    def _write(self, records: list[TraceRecord]) -> Future:
        """Queue the traces; answers do not wait for the commit (reads of the store do), unless
        the writer is behind by more than trace_queue_max_records."""
        if self._redact is not None:
            for record in records:
                record.redact(self._redact)
        done = self.traces.add(records)
        done.add_done_callback(_log_write_failure)
        return done


def _log_write_failure(done: Future) -> None:
    exc = done.exception()
    # The answers stand; /readyz reports the store. A store that cannot write counts and logs
    # its failures itself, once per kind, rather than once per request here.
    if exc is not None and not isinstance(exc, TraceStoreUnavailable):
        log.error("could not write traces: %s", exc)


def validation_error_detail(exc: ValidationError) -> list[dict[str, Any]]:
    """A ValidationError as a JSON-safe list that names each field (`loc`) and what is wrong."""
    return [
        {"loc": list(e["loc"]), "msg": e["msg"], "type": e["type"]}
        for e in exc.errors(include_url=False, include_context=False, include_input=False)
    ]


def _trace_id(request: PlanRequest) -> str:
    """A fresh id, or for a request with a request_id the same id on every retry of it: the trace
    store keeps the first record of an id, so a decision retried after a lost answer (the planner
    killed between its commit and the reply) is recorded once."""
    if request.request_id is None:
        return uuid.uuid4().hex
    return hashlib.blake2b(f"{request.run_id}\0{request.request_id}".encode(), digest_size=16).hexdigest()
