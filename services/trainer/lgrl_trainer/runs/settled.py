"""Finished episodes in the order they began, so that a rolling success rate is not biased by
when the slots started.

The slots start together: at a run's start, on resume, and whenever a new env list rebuilds them
(a promotion, rehearsal opening, the deficit weighting moving a slot). In the first max-steps
after that, a success (KeyCorridorS3R3: about 50 steps) finishes long before a failure (270, the
time limit), so the first few hundred finished episodes are nearly all successes. A window of
finished episodes then reads about 1.0 for an agent that succeeds 88% of the time, and a stage
is promoted or a curriculum finished on it (it happened on resume, 12k frames in).

Whether an episode *began* before a step does not depend on how that episode goes, only on the
ones before it in its slot. So episodes are handed on only once every episode of their env that
began before them has finished (their start is before the env's frontier), in order of start:
that set is an unbiased sample. The price is a lag of at most one episode per slot. Episodes
still waiting when the slots are rebuilt are dropped with the episodes that were cut.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

from lgrl_trainer.rl.vec_env import Episode


class SettledEpisodes:
    """Holds finished episodes until every episode of their env begun before them has finished."""

    def __init__(self) -> None:
        self._epoch: int | None = None
        self._waiting: dict[str, list[Episode]] = {}

    @property
    def waiting(self) -> int:
        return sum(len(eps) for eps in self._waiting.values())

    def settle(self, episodes: Iterable[Episode], epoch: int, frontier: Mapping[str, int]) -> list[Episode]:
        """The episodes that settle with this rollout's: `episodes` finished in slots build `epoch`,
        whose env's oldest running episode began at step `frontier[env_id]` (an env missing there
        has nothing running). Returned by env, each env's in order of start."""
        if epoch != self._epoch:
            self._waiting.clear()  # those slots are gone: their running episodes were cut
            self._epoch = epoch
        for ep in episodes:
            self._waiting.setdefault(ep.env_id, []).append(ep)
        out: list[Episode] = []
        for env_id, eps in self._waiting.items():
            limit = frontier.get(env_id)
            eps.sort(key=lambda e: e.started)
            n = len(eps) if limit is None else next((k for k, e in enumerate(eps) if e.started >= limit), len(eps))
            out.extend(eps[:n])
            del eps[:n]
        return out
