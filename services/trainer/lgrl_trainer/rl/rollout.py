"""Rollout collection: the policy acting in N envs for T steps, written into a RolloutBuffer.

Two collectors with one interface, `start(buffer_index, env_ids)` then `wait() -> RolloutStats`:
- `InlineCollector` collects inside `wait()`, in the learner's process, with the learner's
  weights (no policy lag);
- `CollectorProcess` collects in a subprocess while the learner updates on the previous
  buffer, so env stepping + inference and the PPO update use the two cores at once. Buffers
  and the policy weights it acts with live in shared memory; the learner publishes new weights
  only while the collector is idle (between `wait()` and the next `start()`), so the collector
  acts with weights one update old, which PPO's ratio against the stored behaviour
  log-probabilities corrects.
"""

from __future__ import annotations

import logging
import os
import signal
import time
import traceback
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.multiprocessing as mp

from lgrl_planner.backends.rule import DEFAULT_RULES, RuleOptions
from lgrl_trainer.grounding.rewards import RewardConfig
from lgrl_trainer.planning.interface import Planner
from lgrl_trainer.rl.buffer import RolloutBuffer
from lgrl_trainer.rl.model import ACModel, Obs
from lgrl_trainer.rl.slot_planning import AsyncPlanning
from lgrl_trainer.rl.text_layout import TextLayout
from lgrl_trainer.rl.vec_env import EnvSlots, Episode, PlannerStats

log = logging.getLogger(__name__)

COLLECTOR_NICENESS = 5


@dataclass(frozen=True)
class PlannerSpec:
    """How to build the planner inside whichever process steps the envs (picklable)."""

    url: str | None
    run_id: str
    deadline_s: float = 120.0
    asynchronous: AsyncPlanning | None = field(default_factory=AsyncPlanning)
    """plan off the critical path (lgrl_trainer.rl.slot_planning); None: wait for every answer.
    Only for a planner service: the in-process LocalPlanner answers on this core anyway."""
    rules: RuleOptions = DEFAULT_RULES
    """the in-process LocalPlanner's rule options (TrainConfig.door_subgoals, approach_subgoals)."""

    @property
    def plans_async(self) -> bool:
        return bool(self.url) and self.asynchronous is not None

    def build(self) -> Planner:
        if self.url:
            from lgrl_trainer.planning.planner_client import HttpPlanner

            return HttpPlanner(self.url, run_id=self.run_id, outage_deadline_s=self.deadline_s)
        from lgrl_trainer.planning.local_planner import LocalPlanner

        return LocalPlanner(self.rules)


@dataclass(frozen=True)
class CollectorSpec:
    method: str
    observability: str
    seed: int
    text_layout: TextLayout
    gamma: float
    planner: PlannerSpec | None
    distance_shaping: float = 0.0
    """TrainConfig.distance_shaping: the LGRL reward's shaping coefficient (0: the paper's reward)."""
    noop_penalty: float = 0.0
    """TrainConfig.noop_penalty: the LGRL reward's cost of an action that changes nothing (0: none)."""


@dataclass
class RolloutStats:
    episodes: list[Episode] = field(default_factory=list)
    planner: PlannerStats = field(default_factory=PlannerStats)
    collect_s: float = 0.0
    frames: int = 0
    epoch: int = 0
    """which build of the slots played the rollout (a new env list rebuilds them, cutting every episode)."""
    frontier: dict[str, int] = field(default_factory=dict)
    """EnvSlots.frontier() after the rollout: per env, the first step of its oldest running episode."""


class CollectorFailed(RuntimeError):
    """The collector stopped on an error; `kind` is the exception's class name."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(f"{kind}: {message}")
        self.kind = kind
        self.message = message


def is_planner_outage(exc: BaseException) -> bool:
    kind = exc.kind if isinstance(exc, CollectorFailed) else type(exc).__name__
    return kind == "PlannerUnavailable"


def sample_actions(logits: torch.Tensor, greedy: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """Actions and their log-probabilities; multinomial on softmax avoids Categorical's checks."""
    log_probs = torch.log_softmax(logits, dim=1)
    if greedy:
        actions = log_probs.argmax(1)
    else:
        actions = torch.multinomial(log_probs.exp(), 1).squeeze(1)
    return actions, log_probs.gather(1, actions.unsqueeze(1)).squeeze(1)


class Collector:
    """Owns the envs and the recurrent state between rollouts; acts with `model`."""

    def __init__(self, model: ACModel, spec: CollectorSpec) -> None:
        self.model = model
        self.spec = spec
        # Asynchronous planning builds one planner per PlanPipe worker thread, in the threads.
        sync = spec.planner is not None and not spec.planner.plans_async
        self.planner = spec.planner.build() if sync else None
        self.slots: EnvSlots | None = None
        self._seed = spec.seed
        self._epoch = 0

    def set_env_ids(self, env_ids: list[str]) -> None:
        if self.slots is not None and self.slots.env_ids == env_ids:
            return
        if self.slots is not None:
            self.slots.close()
        planner = self.spec.planner
        run_id = planner.run_id if planner else "run"
        asynchronous = planner.asynchronous if planner is not None and planner.plans_async else None
        self.slots = EnvSlots(
            list(env_ids), self.spec.method, self.spec.observability, self._seed, self.spec.text_layout, self.planner, run_id,
            async_planning=asynchronous, planner_factory=planner.build if asynchronous else None,
            reward_cfg=RewardConfig(distance_shaping=self.spec.distance_shaping, gamma=self.spec.gamma,
                                    noop_penalty=self.spec.noop_penalty),
        )
        self._seed += 1
        self._epoch += 1
        self.slots.reset_all()
        n = len(env_ids)
        self.memory = torch.zeros(n, self.model.memory_size)
        self.mask = torch.zeros(n)  # every env starts an episode

    @torch.no_grad()
    def collect(self, buf: RolloutBuffer) -> RolloutStats:
        t0 = time.perf_counter()
        slots, model, gamma = self.slots, self.model, self.spec.gamma
        slots.episodes = []
        slots.planner_stats = PlannerStats()
        image_np, text_np = torch.from_numpy(slots.image), torch.from_numpy(slots.text)
        text_id = torch.from_numpy(slots.text_id)
        memory, mask = self.memory, self.mask
        # The weights are fixed for the whole rollout: run the text GRU once per distinct text
        # (ids grow as new texts appear) and look the features up by id on every step.
        table = torch.zeros(0, self.model.text_dim)

        def text_features() -> torch.Tensor | None:
            nonlocal table
            if not model.use_text:
                return None
            if len(slots.token_rows) > table.shape[0]:
                new_rows = torch.from_numpy(np.stack(slots.token_rows[table.shape[0] :]))
                table = torch.cat([table, model.text_features(new_rows)])
            return table[text_id]

        for t in range(buf.steps):
            buf.image[t].copy_(image_np)
            buf.text[t].copy_(text_np)
            buf.text_id[t].copy_(text_id)
            buf.memory[t].copy_(memory)
            buf.mask[t].copy_(mask)
            logits, value, new_memory = model(Obs(buf.image[t], buf.text[t]), memory * mask.unsqueeze(1), text_features())
            actions, log_probs = sample_actions(logits)
            buf.action[t].copy_(actions)
            buf.log_prob[t].copy_(log_probs)
            buf.value[t].copy_(value)
            res = slots.step(actions.numpy())
            reward = torch.from_numpy(res.reward)
            if len(res.truncated):
                # Cut by the time limit, not ended: bootstrap with V(s_T) of the final observation.
                idx = torch.from_numpy(res.truncated)
                final = Obs(torch.from_numpy(res.final_image), torch.from_numpy(res.final_text))
                _, v_final, _ = model(final, new_memory[idx])
                reward[idx] += gamma * v_final
            buf.reward[t].copy_(reward)
            done = torch.from_numpy(res.done).float()
            buf.done[t].copy_(done)
            mask = 1.0 - done
            memory = new_memory
        _, last_value, _ = model(Obs(image_np, text_np), memory * mask.unsqueeze(1), text_features())
        buf.last_value.copy_(last_value)
        self.memory, self.mask = memory, mask
        return RolloutStats(slots.episodes, slots.planner_stats, time.perf_counter() - t0, buf.steps * buf.num_envs,
                            self._epoch, slots.frontier())

    def close(self) -> None:
        if self.slots is not None:
            self.slots.close()
        if self.planner is not None:
            self.planner.close()


class InlineCollector:
    """Collects in the learner's process, during `wait()`."""

    def __init__(self, model: ACModel, spec: CollectorSpec, buffers: list[RolloutBuffer]) -> None:
        self.collector = Collector(model, spec)
        self.buffers = buffers
        self._job: tuple[int, list[str]] | None = None

    def start(self, index: int, env_ids: list[str]) -> None:
        self._job = (index, list(env_ids))

    def wait(self) -> RolloutStats:
        index, env_ids = self._job
        self.collector.set_env_ids(env_ids)
        return self.collector.collect(self.buffers[index])

    def close(self) -> None:
        self.collector.close()


def _collector_main(conn, model: ACModel, spec: CollectorSpec, buffers: list[RolloutBuffer], threads: int, log_level: int) -> None:
    from lgrl_trainer.logging_setup import configure_logging

    configure_logging(log_level, "collector")
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the learner owns shutdown (checkpoint first)
    # The learner's update is the critical path (the collector waits for it, with time to spare):
    # on a machine with as many cores as busy threads, let the OS run the learner's threads first.
    os.nice(COLLECTOR_NICENESS)
    torch.set_num_threads(threads)
    torch.manual_seed(spec.seed)  # action sampling: a fresh process would start from torch's fixed default seed
    collector = None
    try:
        collector = Collector(model, spec)
        while True:
            msg = conn.recv()
            if msg[0] == "stop":
                break
            _, index, env_ids = msg
            collector.set_env_ids(env_ids)
            conn.send(("ok", collector.collect(buffers[index])))
    except (KeyboardInterrupt, EOFError, BrokenPipeError):
        pass  # the learner handles SIGINT and checkpoints; a closed pipe means it is gone (killed)
    except Exception as exc:  # noqa: BLE001 - reported to the learner, which decides
        try:
            conn.send(("error", type(exc).__name__, f"{exc}\n{traceback.format_exc()}"))
        except OSError:
            pass  # the learner is gone too
    finally:
        if collector is not None:
            collector.close()


class CollectorProcess:
    """Collects in a spawned subprocess; `model` must be in shared memory (see module docstring)."""

    def __init__(self, model: ACModel, spec: CollectorSpec, buffers: list[RolloutBuffer], threads: int = 1) -> None:
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self.process = ctx.Process(
            target=_collector_main,
            args=(child, model, spec, buffers, threads, logging.getLogger().level),
            daemon=True,
            name="lgrl-collector",
        )
        self.process.start()
        child.close()
        self._busy = False

    def start(self, index: int, env_ids: list[str]) -> None:
        self._conn.send(("collect", index, list(env_ids)))
        self._busy = True

    def wait(self) -> RolloutStats:
        while not self._conn.poll(1.0):
            if not self.process.is_alive():
                raise CollectorFailed("CollectorDied", f"the collector process exited with code {self.process.exitcode}")
        try:
            msg = self._conn.recv()
        except (EOFError, ConnectionResetError) as exc:  # it died mid-answer
            self.process.join(timeout=5)
            raise CollectorFailed("CollectorDied", f"the collector process exited with code {self.process.exitcode} ({exc!r})") from exc
        self._busy = False
        if msg[0] == "error":
            raise CollectorFailed(msg[1], msg[2])
        return msg[1]

    def close(self) -> None:
        if self.process.is_alive():
            try:
                if self._busy:
                    self._conn.poll(30.0)  # let a running rollout finish writing before it stops
                self._conn.send(("stop",))
            except (BrokenPipeError, OSError):
                pass
            self.process.join(timeout=10)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(timeout=5)
        self._conn.close()


__all__ = [
    "Collector",
    "CollectorFailed",
    "CollectorProcess",
    "CollectorSpec",
    "InlineCollector",
    "PlannerSpec",
    "RolloutStats",
    "is_planner_outage",
    "sample_actions",
]
