"""Planning off the critical path (lgrl_trainer.rl.slot_planning), against a real `lgrl-planner serve`
on 127.0.0.1: on loopback it gives the synchronous run step for step; with answers held back it
keeps the tracker's rewards exact (a delayed answer, one that comes after its subgoal was reached,
one that comes after its episode ended), and with a planner 300 ms away episodes start planned.

Answers are held back by a gate in front of the real HTTP client: the test lets each batch through
and waits until its answer is back, so the step an answer arrives at is fixed and the rewards are
exact, not timing-dependent."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import pytest

from lgrl_shared.schemas import PlanError, PlanRequest, PlanResponse
from lgrl_trainer.grounding.executor import ScriptedExecutor
from lgrl_trainer.grounding.rewards import subgoal_reward
from lgrl_trainer.planning.planner_client import HttpPlanner
from lgrl_trainer.planning.planner_process import PlannerProcess
from lgrl_trainer.rl.slot_planning import AsyncPlanning
from lgrl_trainer.rl.vec_env import EnvSlots
from lgrl_trainer.tools.latency_proxy import LatencyProxy

ENV = "MiniGrid-UnlockPickup-v0"


@pytest.fixture(scope="module")
def planner_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    with PlannerProcess(tmp_path_factory.mktemp("planner")) as planner:
        yield planner.url


class Gate:
    """Lets planner batches through one ticket at a time and counts the answers that came back."""

    def __init__(self) -> None:
        self._tickets = threading.Semaphore(0)
        self._answered = 0
        self._cond = threading.Condition()

    def allow(self, batches: int = 1) -> None:
        for _ in range(batches):
            self._tickets.release()

    def wait_answered(self, n: int, slots: EnvSlots, ready: int = 1, timeout_s: float = 60.0) -> None:
        """Until n batches have been answered and `ready` of them wait in the slots' pipe, so the
        next step installs them."""
        with self._cond:
            assert self._cond.wait_for(lambda: self._answered >= n, timeout_s), f"{self._answered} answers, waited for {n}"
        pipe = slots._async.pipe
        deadline = time.monotonic() + timeout_s
        while pipe.ready < ready:  # the worker puts the answer on the pipe's queue just after the gate counts it
            assert time.monotonic() < deadline, f"{pipe.ready} answers ready, waited for {ready}"
            time.sleep(0.01)

    def planner(self, url: str) -> _GatedPlanner:
        return _GatedPlanner(self, HttpPlanner(url, outage_deadline_s=30))


class _GatedPlanner:
    def __init__(self, gate: Gate, inner: HttpPlanner) -> None:
        self.gate, self.inner = gate, inner

    def plan_batch(self, requests: Sequence[PlanRequest]) -> list[PlanResponse | PlanError]:
        assert self.gate._tickets.acquire(timeout=120), "a batch waited for a ticket for 2 minutes"
        results = self.inner.plan_batch(requests)
        with self.gate._cond:
            self.gate._answered += 1
            self.gate._cond.notify_all()
        return results

    def close(self) -> None:
        self.inner.close()


def random_run(slots: EnvSlots, steps: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, list]:
    """Rewards and the token row of every slot at every step, random actions from a fixed seed."""
    rng = np.random.default_rng(seed)
    slots.reset_all()
    rewards, texts = [], [slots.text.copy()]
    for _ in range(steps):
        rewards.append(slots.step(rng.integers(0, 7, size=len(slots.envs))).reward.copy())
        texts.append(slots.text.copy())
    return np.array(rewards), np.array(texts), [(e.ret, e.length, e.success, e.subgoals) for e in slots.episodes]


def test_on_loopback_the_asynchronous_path_gives_the_synchronous_run(planner_url: str) -> None:
    sync = EnvSlots([ENV] * 8, "lgrl", seed=11, planner=HttpPlanner(planner_url))
    # A budget the loopback planner answers within even on a busy machine: every answer is on time.
    fast = EnvSlots([ENV] * 8, "lgrl", seed=11, async_planning=AsyncPlanning(wait_ms=20_000),
                    planner_factory=lambda: HttpPlanner(planner_url))
    try:
        expected, got = random_run(sync, 700), random_run(fast, 700)
    finally:
        sync.close(), fast.close()
    assert np.array_equal(expected[0], got[0]), "rewards differ"
    assert np.array_equal(expected[1], got[1]), "subgoal texts differ"
    assert expected[2] == got[2] and len(got[2]) >= 16
    assert expected[0].sum() > 0  # subgoals were paid
    s = fast.planner_stats
    assert (s.late, s.provisional, s.dropped, s.standby) == (0, 0, 0, 0)
    assert (s.calls, s.requests) == (sync.planner_stats.calls, sync.planner_stats.requests)


class Scripted:
    """One slot driven by the shortest-path executor on the subgoal the slot's tracker holds."""

    def __init__(self, slots: EnvSlots) -> None:
        self.slots, self.executor = slots, ScriptedExecutor()
        self.actions: list[int] = []
        self.rewards: list[float] = []
        self.texts: list[list[int]] = []

    def start(self) -> None:
        self.slots.reset_all()
        self.executor.reset(self.slots.envs[0], {"image": self.slots.image[0]})
        self.texts.append(self.slots.text[0].tolist())

    def step(self) -> bool:
        s, tr = self.slots, self.slots.trackers[0]
        action = self.executor.act(s.envs[0], {"image": s.image[0]}, tr.subgoal, tr.plan)
        res = s.step(np.array([action]))
        self.actions.append(action)
        self.rewards.append(float(res.reward[0]))
        self.texts.append(s.text[0].tolist())
        if res.done[0]:
            self.executor.reset(s.envs[0], {"image": s.image[0]})
        return bool(res.done[0])

    def until(self, condition, limit: int = 300) -> None:
        for _ in range(limit):
            if condition():
                return
            self.step()
        raise AssertionError("condition not reached")


def replay_sync(planner_url: str, actions: list[int]) -> tuple[list[float], list[list[int]]]:
    """The synchronous path with the same seed and actions."""
    slots = EnvSlots([ENV], "lgrl", seed=5, planner=HttpPlanner(planner_url))
    try:
        slots.reset_all()
        texts = [slots.text[0].tolist()]
        rewards = []
        for a in actions:
            rewards.append(float(slots.step(np.array([a])).reward[0]))
            texts.append(slots.text[0].tolist())
        return rewards, texts
    finally:
        slots.close()


def gated_slot(planner_url: str, gate: Gate) -> EnvSlots:
    # wait 0 ms: a step never waits, so an answer the gate holds is late; no standby (rule 3 has its own test)
    return EnvSlots([ENV], "lgrl", seed=5, async_planning=AsyncPlanning(wait_ms=0, standby=False),
                    planner_factory=lambda: gate.planner(planner_url))


def test_a_delayed_answer_changes_no_reward(planner_url: str) -> None:
    gate = Gate()
    slots = gated_slot(planner_url, gate)
    run = Scripted(slots)
    try:
        gate.allow(1)  # the first subgoal, before the first step
        run.start()
        tracker = slots.trackers[0]
        first, plan_len = tracker.subgoal, len(tracker.plan)
        run.until(lambda: tracker.subgoals_done == 1)  # the next request is held back
        t1 = tracker.episode_steps
        assert tracker.subgoal == tracker.plan[0] and tracker.subgoal != first  # provisional: next of the plan
        stats = slots.planner_stats
        assert (stats.late, stats.provisional) == (1, 1)
        for _ in range(3):
            run.step()
        assert tracker.subgoals_done == 1  # still on the provisional subgoal: one request held
        gate.allow(1)
        gate.wait_answered(2, slots)
        gate.allow(50)  # from here on answers come when they come
        run.until(lambda: tracker.subgoals_done >= 2)
        assert stats.dropped == 0
    finally:
        slots.close()
    expected, texts = replay_sync(planner_url, run.actions)
    assert run.rewards == expected and run.texts == texts
    # the first subgoal's exact LGRL share, paid on the step it completed (before any delay)
    paid = [r for r in run.rewards if r > 0]
    assert paid[0] == pytest.approx(subgoal_reward(1, plan_len, t1, slots.envs[0].max_steps), abs=1e-7)


def test_an_answer_after_its_subgoal_was_reached_is_dropped_and_nothing_pays_twice(planner_url: str) -> None:
    gate = Gate()
    slots = gated_slot(planner_url, gate)
    run = Scripted(slots)
    try:
        gate.allow(1)
        run.start()
        tracker = slots.trackers[0]
        run.until(lambda: tracker.subgoals_done == 1)
        run.until(lambda: tracker.subgoals_done == 2)  # the provisional subgoal done before its answer came
        # Two requests are held now, boundary 1's and boundary 2's: both come back before the next step
        # (one ticket would go to whichever worker thread takes it first).
        gate.allow(2)
        gate.wait_answered(3, slots, ready=2)
        run.step()
        assert slots.planner_stats.dropped == 1  # the answer for boundary 1: that subgoal is done
        gate.allow(50)
        run.until(lambda: tracker.subgoals_done >= 3)
    finally:
        slots.close()
    expected, texts = replay_sync(planner_url, run.actions)
    assert run.rewards == expected and run.texts == texts
    assert sum(r > 0 for r in run.rewards) == 3  # three subgoals, each paid once


def test_an_answer_after_its_episode_ended_is_dropped(planner_url: str) -> None:
    gate = Gate()
    slots = gated_slot(planner_url, gate)
    run = Scripted(slots)
    try:
        gate.allow(1)
        run.start()
        ended = False
        while not ended:  # the whole episode on provisional subgoals, every answer held back
            ended = run.step()
            assert len(run.actions) < 300
        stats = slots.planner_stats
        # one request a batch: the first subgoal (answered), the ended episode's boundaries (held),
        # and the new episode's first subgoal, asked on the step that ended the old one (held)
        assert stats.requests == stats.calls
        held = stats.calls - 2
        assert held >= 2 and slots.episodes[-1].success
        assert slots.trackers[0].subgoal is None  # the new episode waits for its first answer
        gate.allow(held + 1)
        gate.wait_answered(stats.calls, slots, ready=held + 1)
        run.step()
        assert stats.dropped == held
        assert slots.trackers[0].subgoal is not None and slots.trackers[0].planner_calls == 1
    finally:
        slots.close()
    steps = len(run.actions) - 1  # up to the step that ended the episode
    expected, texts = replay_sync(planner_url, run.actions[:steps])
    assert run.rewards[:steps] == expected and run.texts[:steps] == texts[:steps]


def test_with_a_planner_300_ms_away_episodes_start_from_planned_standbys(planner_url: str, tmp_path: Path) -> None:
    with LatencyProxy(planner_url, 300, log_path=tmp_path / "proxy.log") as proxy:
        slots = EnvSlots(["MiniGrid-GoToObject-6x6-N2-v0"] * 4, "lgrl", seed=2, async_planning=AsyncPlanning(),
                         planner_factory=lambda: HttpPlanner(proxy.url))
        rng = np.random.default_rng(1)
        try:
            slots.reset_all()
            planned_starts = 0
            # Steps paced like a policy's (a few ms each), for up to 30 s of wall time: a planner 300
            # ms away answers a batch every ~60 steps, and how many steps that is must not depend on
            # how fast this machine steps four small envs.
            deadline = time.monotonic() + 30
            while slots.planner_stats.standby < 3 and time.monotonic() < deadline:
                time.sleep(0.005)
                before = slots.planner_stats.standby
                res = slots.step(rng.integers(0, 7, size=4))
                if slots.planner_stats.standby > before:
                    for i in np.flatnonzero(res.done):
                        tr = slots.trackers[i]
                        if tr.episode_steps == 0 and not tr.needs_plan:
                            planned_starts += 1  # (a subgoal that held at once is in the history, held)
                            assert tr.subgoal is not None and slots.envs[i].step_count == 0
        finally:
            slots.close()
    stats = slots.planner_stats
    assert stats.standby > 0 and planned_starts == stats.standby
    assert stats.late > 0 and stats.errors == 0


def test_a_seeded_training_run_on_loopback_is_the_synchronous_one(planner_url: str, tmp_path: Path) -> None:
    """`lgrl-trainer train` end to end: the default (asynchronous) path with a budget the loopback
    planner answers within logs the same returns, subgoals and losses as --planner-sync."""
    import csv
    import subprocess
    import sys

    logs = []
    for name, extra in (("sync", ["--planner-sync"]), ("async", ["--planner-wait-ms", "20000"])):
        run_dir = tmp_path / name
        cmd = [sys.executable, "-m", "lgrl_trainer.cli", "train", "--no-tensorboard", "--env", ENV, "--method", "lgrl",
               "--num-envs", "8", "--rollout-len", "32", "--frames", "1536", "--seed", "3", "--planner-url", planner_url,
               "--run-dir", str(run_dir), *extra]
        out = subprocess.run(cmd, capture_output=True, timeout=300)
        assert out.returncode == 0, out.stderr.decode()[-3000:]
        with open(run_dir / "log.csv", newline="") as f:
            logs.append(list(csv.DictReader(f)))
    keys = ("frames", "charts/episodes", "charts/return", "charts/subgoals_per_episode", "planner/requests",
            "losses/policy_loss", "losses/value_loss", "losses/entropy")
    assert [[r[k] for k in keys] for r in logs[0]] == [[r[k] for k in keys] for r in logs[1]]
    assert all(int(r["planner/late"]) == 0 for r in logs[1]) and len(logs[1]) == 6
