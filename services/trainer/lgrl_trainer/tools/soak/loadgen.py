"""The soak's load generator: keep-alive connections sending /v1/plan and /v1/plan/batch requests
built from real WorldStates, and what it saw (LoadStats)."""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import random
import time
from dataclasses import dataclass, field
from typing import Any

from lgrl_planner.loadgen import Connection, LoadgenError, post_request
from lgrl_shared.schemas import BatchPlanResponse, PlanError, PlanResponse
from pydantic import ValidationError

from lgrl_trainer.rl.vec_env import is_no_plan

log = logging.getLogger(__name__)

# The load generator's worlds: real envs, several missions and layouts.
LOADGEN_ENVS = ("MiniGrid-UnlockPickup-v0", "MiniGrid-KeyCorridorS3R3-v0", "MiniGrid-DoorKey-8x8-v0", "BabyAI-GoToObj-v0")
HIT_TAGS = 4  # keys per world that repeat (cache hits once seen); a miss gets a key never sent before
MAX_FAILURE_SAMPLES = 20


@dataclass
class LoadStats:
    """What the load generator saw in one phase (warm-up or the measured window)."""

    plan_requests: int = 0
    batch_requests: int = 0
    decisions: int = 0
    cached: int = 0
    no_plan: int = 0
    failed: int = 0
    failures: list[str] = field(default_factory=list)
    plan_ms: list[float] = field(default_factory=list)
    batch_ms: list[float] = field(default_factory=list)

    def fail(self, decisions: int, reason: str) -> None:
        self.failed += decisions
        if len(self.failures) < MAX_FAILURE_SAMPLES:
            self.failures.append(reason)
            log.warning("load generator: failed decision(s): %s", reason)


class _Broken(Exception):
    """The connection is unusable after a failure (already counted); open another."""


class LoadGenerator:
    """--clients keep-alive connections, each sending one request at a time until stopped."""

    def __init__(self, port: int | list[int], worlds: list[dict[str, Any]], args: argparse.Namespace) -> None:
        # Several ports (planner replicas): each connection goes to the next in turn.
        self.ports = [port] if isinstance(port, int) else list(port)
        self.port, self.hostport = self.ports[0], f"127.0.0.1:{self.ports[0]}"
        self._connections = 0
        self.worlds = worlds
        self.batch_share, self.batch_size, self.miss_share = args.batch_share, args.batch_size, args.miss_share
        self.timeout_s = args.timeout
        self._rng = random.Random(args.seed)
        self._fresh = 0
        self.stats = LoadStats()  # replaced by the caller at each phase boundary

    def _item(self) -> dict[str, Any]:
        world = dict(self._rng.choice(self.worlds))
        if self._rng.random() < self.miss_share:
            tag, self._fresh = f"m{self._fresh}", self._fresh + 1
        else:
            tag = f"h{self._rng.randrange(HIT_TAGS)}"
        # Neither the description nor the rule planner reads env_id, so the tag changes only the
        # cache key; the step is left out of the key, so a varied step still hits.
        world["env_id"] = f"{world['env_id']}#soak-{tag}"
        world["step"] = self._rng.randrange(world["max_steps"])
        return {"run_id": "soak-loadgen", "episode_id": f"lg-{tag}", "world": world}

    def _next(self) -> tuple[str, bytes, int]:
        if self._rng.random() < self.batch_share:
            items = [self._item() for _ in range(self.batch_size)]
            path, body = "/v1/plan/batch", {"requests": items}
        else:
            path, body, items = "/v1/plan", self._item(), [None]
        return path, post_request(path, json.dumps(body, separators=(",", ":")).encode(), self.hostport), len(items)

    async def client_loop(self, stop: asyncio.Event) -> None:
        """One connection's loop; a broken connection is counted and replaced."""
        while not stop.is_set():
            port = self.ports[self._connections % len(self.ports)]
            self._connections += 1
            try:
                async with Connection("127.0.0.1", port) as conn:
                    while not stop.is_set():
                        await self._one(conn)
            except _Broken:
                continue
            except OSError as exc:  # could not connect (or close): the planner is not there
                self.stats.fail(1, f"connect: {type(exc).__name__}: {exc}")
                await asyncio.sleep(0.5)

    async def _one(self, conn: Connection) -> None:
        path, request, n = self._next()
        stats = self.stats
        t0 = time.perf_counter()
        try:
            response = await asyncio.wait_for(conn.send(request), self.timeout_s)
        except TimeoutError:
            stats.fail(n, f"{path}: no answer within {self.timeout_s:g}s")
            raise _Broken from None
        except (OSError, asyncio.IncompleteReadError, LoadgenError, ValueError) as exc:
            stats.fail(n, f"{path}: {type(exc).__name__}: {exc}")
            raise _Broken from None
        ms = (time.perf_counter() - t0) * 1000.0
        if path == "/v1/plan":
            stats.plan_requests += 1
            stats.plan_ms.append(ms)
        else:
            stats.batch_requests += 1
            stats.batch_ms.append(ms)
        self._check(stats, path, response.status, response.body, n)

    @staticmethod
    def _check(stats: LoadStats, path: str, status: int, body: bytes, n: int) -> None:
        """Count the answer's decisions; anything but a well-formed answer is a failure."""
        if status != 200:
            try:
                error = PlanError.model_validate_json(body) if path == "/v1/plan" else None
            except ValidationError:
                error = None
            if error is not None and is_no_plan(error):
                stats.no_plan += 1
            else:
                stats.fail(n, f"{path}: HTTP {status}: {body[:200]!r}")
            return
        try:
            results: list[PlanResponse | PlanError] = (
                [PlanResponse.model_validate_json(body)] if path == "/v1/plan" else BatchPlanResponse.model_validate_json(body).responses
            )
        except ValidationError as exc:
            stats.fail(n, f"{path}: unparseable answer: {str(exc)[:200]}")
            return
        if len(results) != n:
            stats.fail(n, f"{path}: {len(results)} results for {n} requests")
            return
        for result in results:
            if isinstance(result, PlanResponse):
                stats.decisions += 1
                stats.cached += result.cached
            elif is_no_plan(result):
                stats.no_plan += 1
            else:
                stats.fail(1, f"{path}: error item: {result.error}: {result.detail}")


def make_worlds(env_ids: tuple[str, ...], seeds: int, seed: int) -> list[dict[str, Any]]:
    """Real WorldStates (full view): each env at reset and after a few random turns and moves
    (no pick-up or toggle, so no mission is spoiled)."""
    from lgrl_trainer.grounding.world import world_state
    from lgrl_trainer.rl.vec_env import make_env

    rng = random.Random(seed)
    worlds = []
    for env_id in env_ids:
        env = make_env(env_id)
        for s in range(seeds):
            env.reset(seed=seed * 1000 + s)
            for _ in range(rng.randrange(12)):
                env.step(rng.choice((0, 1, 2)))  # left, right, forward
            worlds.append(world_state(env, "full", env_id=env_id).model_dump(mode="json"))
        env.close()
    return worlds


async def prefill(port: int, worlds: list[dict[str, Any]], n: int, stats: LoadStats, *, batch: int = 256, connections: int = 2) -> None:
    """n decisions with keys never sent before, in batches (the planner's fastest path)."""
    hostport = f"127.0.0.1:{port}"
    starts = list(range(0, n, batch))

    async def sender() -> None:
        async with Connection("127.0.0.1", port) as conn:
            while starts:
                first = starts.pop()
                items = []
                for i in range(first, min(n, first + batch)):
                    world = {**worlds[i % len(worlds)], "env_id": f"{worlds[i % len(worlds)]['env_id']}#soak-p{i}"}
                    items.append({"run_id": "soak-loadgen", "episode_id": "lg-prefill", "world": world})
                body = json.dumps({"requests": items}, separators=(",", ":")).encode()
                response = await conn.send(post_request("/v1/plan/batch", body, hostport))
                LoadGenerator._check(stats, "/v1/plan/batch", response.status, response.body, len(items))

    t0 = time.monotonic()
    await asyncio.gather(*(sender() for _ in range(connections)))
    if n:
        log.info("prefill: %d decisions in %.0f s", n, time.monotonic() - t0)


async def plannable(port: int, worlds: list[dict[str, Any]]) -> tuple[list[dict[str, Any]], LoadStats]:
    """The worlds the rule planner has a plan for (one batch); the answers are counted too."""
    stats = LoadStats()
    body = json.dumps({"requests": [{"run_id": "soak-loadgen", "episode_id": "lg-check", "world": w} for w in worlds]}).encode()
    async with Connection("127.0.0.1", port) as conn:
        response = await conn.send(post_request("/v1/plan/batch", body, f"127.0.0.1:{port}"))
    LoadGenerator._check(stats, "/v1/plan/batch", response.status, response.body, len(worlds))
    if stats.failed:
        raise RuntimeError(f"the planner failed on the load generator's worlds: {stats.failures[:3]}")
    answers = BatchPlanResponse.model_validate_json(response.body).responses
    return [w for w, a in zip(worlds, answers) if isinstance(a, PlanResponse)], stats
