"""Two workers on one planner at once keep their traces apart by run_id (issue 4, checks).

Real processes, no mocks: one `lgrl-planner serve`, two `lgrl-trainer train` runs against it at
the same time (own run dirs, own seeds). Both episode numberings start at s0-e0, so the traces
are only kept apart if every decision carries its run's run_id and the store filters on it.
"""

from __future__ import annotations

import json
import subprocess
import time
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from planner_server import PlannerProcess, console_script, running_planner  # tests/e2e helper
from test_trainer_planner_outage import all_traces, csv_rows, spawn, spawned, tail  # noqa: F401  (spawned: fixture)

ENV_ID = "MiniGrid-GoToObject-6x6-N2-v0"  # short episodes: many episodes and decisions per run
FRAMES, NUM_ENVS, ROLLOUT_LEN = 8192, 8, 32  # 32 updates of 256 frames per worker
SEEDS = (1, 2)
PAGE = 500  # the largest page; a run has thousands of decisions, so the cursor is followed


@pytest.fixture()
def planner(tmp_path: Path) -> Iterator[PlannerProcess]:
    with running_planner(tmp_path) as proc:
        yield proc


def start_worker(procs: list[subprocess.Popen], url: str, run_dir: Path, seed: int) -> subprocess.Popen:
    return spawn(procs, [
        console_script("lgrl-trainer"), "train", "--no-tensorboard", "--env", ENV_ID, "--method", "lgrl",
        "--planner-url", url, "--frames", str(FRAMES), "--num-envs", str(NUM_ENVS), "--rollout-len", str(ROLLOUT_LEN),
        "--seed", str(seed), "--run-dir", str(run_dir),
    ], run_dir.with_suffix(".log"))  # fmt: skip


def by_episode(traces: list[dict]) -> dict[str, list[dict]]:
    groups: dict[str, list[dict]] = defaultdict(list)
    for t in sorted(traces, key=lambda t: t["ts"]):
        groups[t["episode_id"]].append(t)
    return groups


def test_two_workers_on_one_planner_keep_their_traces_apart(
    tmp_path: Path, planner: PlannerProcess, spawned: list[subprocess.Popen]
) -> None:
    run_dirs = [tmp_path / f"worker-seed{seed}" for seed in SEEDS]
    workers = [start_worker(spawned, planner.url, run_dir, seed) for run_dir, seed in zip(run_dirs, SEEDS)]
    deadline = time.monotonic() + 300
    for worker, run_dir in zip(workers, run_dirs):
        try:
            rc = worker.wait(timeout=max(1.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            pytest.fail(f"{run_dir.name} did not finish in 300s:\n{tail(run_dir.with_suffix('.log'))}")
        assert rc == 0, f"{run_dir.name} exited with {rc}:\n{tail(run_dir.with_suffix('.log'))}"
        rows = csv_rows(run_dir)
        assert int(rows[-1]["frames"]) >= FRAMES and all(int(r["planner/errors"]) == 0 for r in rows)

    run_ids = [json.loads((d / "run.json").read_text())["run_id"] for d in run_dirs]
    assert run_ids[0] != run_ids[1]
    runs = {r["run_id"]: r for r in httpx.get(f"{planner.url}/v1/runs", timeout=30).raise_for_status().json()}
    assert set(runs) == set(run_ids), f"/v1/runs lists {sorted(runs)}, the workers are {run_ids}"
    a, b = (runs[r] for r in run_ids)
    assert a["first_seen"] < b["last_seen"] and b["first_seen"] < a["last_seen"], "the two runs did not overlap in time"

    traces = {run_id: all_traces(planner.url, limit=PAGE, run_id=run_id) for run_id in run_ids}
    everything = all_traces(planner.url, limit=PAGE)
    for run_id, run_dir in zip(run_ids, run_dirs):
        mine = traces[run_id]
        assert len(mine) > PAGE, f"{len(mine)} traces: too few to follow the cursor"
        assert {t["run_id"] for t in mine} == {run_id}
        assert len({t["id"] for t in mine}) == len(mine), "a trace came back twice while paging"
        episodes = by_episode(mine)
        assert runs[run_id]["decisions"] == len(mine) and runs[run_id]["episodes"] == len(episodes)
        # The concurrent collector's last rollout is traced but never logged: at least the logged calls.
        assert len(mine) >= sum(int(r["planner/requests"]) for r in csv_rows(run_dir)) > 0
        for episode_id, decisions in episodes.items():
            # One episode of one run: one env and one mission, its steps in order.
            assert len({(t["env_id"], t["world"]["mission"]) for t in decisions}) == 1, (run_id, episode_id)
            steps = [t["step"] for t in decisions]
            assert steps == sorted(steps), (run_id, episode_id, steps)
    ids = [{t["id"] for t in traces[r]} for r in run_ids]
    assert not ids[0] & ids[1]
    assert {t["id"] for t in everything} == ids[0] | ids[1] and len(everything) == len(ids[0]) + len(ids[1])

    # Episode ids repeat across runs (both number theirs from s0-e0): scoped by run_id, an episode
    # holds only that run's decisions; unscoped, it holds both runs' and nothing else.
    groups = {r: by_episode(traces[r]) for r in run_ids}
    shared = sorted(set(groups[run_ids[0]]) & set(groups[run_ids[1]]))
    for episode_id in shared[:3] + sorted(groups[run_ids[0]])[:1] + sorted(groups[run_ids[1]])[:1]:
        expected = {r: {t["id"] for t in groups[r].get(episode_id, [])} for r in run_ids}
        for run_id in run_ids:
            scoped = all_traces(planner.url, run_id=run_id, episode_id=episode_id)
            assert {t["id"] for t in scoped} == expected[run_id], (run_id, episode_id)
        unscoped = all_traces(planner.url, episode_id=episode_id)
        assert {t["id"] for t in unscoped} == expected[run_ids[0]] | expected[run_ids[1]], episode_id
