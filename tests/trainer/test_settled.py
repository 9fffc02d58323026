"""Rolling windows take episodes in the order they began (lgrl_trainer.runs.settled): exact on
the hand-off, and the bias it removes, on a simulated start and on real Minigrid slots."""

from __future__ import annotations

import numpy as np
import pytest

from lgrl_trainer.rl.vec_env import EnvSlots, Episode
from lgrl_trainer.runs.settled import SettledEpisodes

ENV = "MiniGrid-GoToDoor-5x5-v0"
OTHER = "MiniGrid-GoToObject-6x6-N2-v0"


def _ep(started: int, success: bool = True, env_id: str = ENV) -> Episode:
    return Episode(env_id, 1.0 if success else 0.0, 5, success, 0, started)


def test_an_episode_waits_for_every_episode_of_its_env_begun_before_it() -> None:
    s = SettledEpisodes()
    # slot A ran episodes from steps 0 and 4; slot B's episode from step 0 is still running
    assert s.settle([_ep(0), _ep(4)], epoch=1, frontier={ENV: 0}) == []
    assert s.waiting == 2
    # B's finished (begun at 0), B runs one from step 9, A one from step 7: 0, 0 and 4 settle, in order
    out = s.settle([_ep(0, False)], epoch=1, frontier={ENV: 7})
    assert [(e.started, e.success) for e in out] == [(0, True), (0, False), (4, True)]
    assert s.waiting == 0


def test_an_episode_begun_at_the_frontier_waits() -> None:
    s = SettledEpisodes()
    assert s.settle([_ep(3)], epoch=1, frontier={ENV: 3}) == []
    assert [e.started for e in s.settle([], epoch=1, frontier={ENV: 4})] == [3]


def test_envs_settle_apart_and_an_env_with_nothing_running_settles_at_once() -> None:
    s = SettledEpisodes()
    out = s.settle([_ep(2), _ep(2, env_id=OTHER)], epoch=1, frontier={ENV: 1})
    assert [(e.env_id, e.started) for e in out] == [(OTHER, 2)]


def test_a_rebuild_of_the_slots_drops_the_waiting_episodes() -> None:
    s = SettledEpisodes()
    s.settle([_ep(5)], epoch=1, frontier={ENV: 0})
    out = s.settle([_ep(0, False)], epoch=2, frontier={ENV: 9})
    assert [(e.started, e.success) for e in out] == [(0, False)]
    assert s.waiting == 0


def _simulate(p: float, slots: int, steps: int, seed: int) -> tuple[list[bool], list[bool]]:
    """Slots started together; a success takes 50 steps, a failure 270 (S3R3's time limit).
    Returns the outcomes in the order they finished and in the order SettledEpisodes gives them."""
    rng = np.random.default_rng(seed)
    settled = SettledEpisodes()
    started = [0] * slots
    outcome = [bool(rng.random() < p) for _ in range(slots)]
    by_finish: list[bool] = []
    by_start: list[bool] = []
    for t in range(steps):
        done = []
        for i in range(slots):
            if t + 1 - started[i] == (50 if outcome[i] else 270):
                done.append(Episode(ENV, 0.0, t + 1 - started[i], outcome[i], 0, started[i]))
                started[i], outcome[i] = t + 1, bool(rng.random() < p)
        by_finish += [e.success for e in done]
        by_start += [e.success for e in settled.settle(done, 1, {ENV: min(started)})]
    return by_finish, by_start


def test_the_first_window_after_the_slots_start_together_is_no_longer_biased() -> None:
    """48 slots (S3R3's share of 64) at 88% success: the first 200 episodes to finish read about
    0.98; the first 200 to settle read the true rate."""
    firsts_finish, firsts_start = [], []
    for seed in range(20):
        by_finish, by_start = _simulate(0.88, 48, 1200, seed)
        firsts_finish.append(np.mean(by_finish[:200]))
        firsts_start.append(np.mean(by_start[:200]))
    assert np.mean(firsts_finish) > 0.95
    assert np.mean(firsts_start) == pytest.approx(0.88, abs=0.02)


def test_real_slots_stamp_each_episode_with_its_first_step_and_report_the_frontier() -> None:
    slots = EnvSlots([ENV, ENV, OTHER], "base", seed=3)
    slots.reset_all()
    rng = np.random.default_rng(0)
    assert slots.frontier() == {ENV: 0, OTHER: 0}
    begun = {i: 0 for i in range(3)}
    for t in range(200):
        slots.episodes = []
        res = slots.step(rng.integers(0, 3, size=3))
        finished = [i for i in range(3) if res.done[i]]
        assert [e.started for e in slots.episodes] == [begun[i] for i in finished]
        for i in finished:
            begun[i] = t + 1  # its next episode acts first in the next step
        assert slots.frontier() == {ENV: min(begun[0], begun[1]), OTHER: begun[2]}
    slots.close()
