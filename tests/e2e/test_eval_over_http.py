"""Issue 3's check: `lgrl-trainer eval --agent scripted` over HTTP gives the same success table as
in-process, on the grounding issue's envs and seeds, and the run's decisions can be read back
from the planner's trace API.

A real `lgrl-planner serve` (127.0.0.1, a free port, a tmp data dir) answers the HTTP runs; the
in-process runs use the rule planner without the service. The two must agree exactly on success
rate, average steps and planner calls per episode for every env: the service's cache, its answer
validation and the wire format may change nothing the agent does. Then the traces of the HTTP run
(`run_id` eval-<observability>) are paged through GET /v1/traces: one per planner call, per env.
"""

from __future__ import annotations

import json
import subprocess
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from lgrl_trainer.rl.config import GROUNDING_ENVS
from planner_server import PlannerProcess, console_script, running_planner  # tests/e2e helper

# The grounding issue's envs (the Makefile's SCRIPTED_ENVS, its full 1000-seed scripted check) up to
# KeyCorridorS3R3: the larger KeyCorridors (S4R3-S6R3) cost as much again as all of these together
# and exercise no other part of the wire; tests/trainer/test_scripted_eval.py runs them in-process.
LARGE_KEYCORRIDORS = ("MiniGrid-KeyCorridorS4R3-v0", "MiniGrid-KeyCorridorS5R3-v0", "MiniGrid-KeyCorridorS6R3-v0")
ENVS = [e for e in GROUNDING_ENVS if e not in LARGE_KEYCORRIDORS]
EPISODES = 20
SEED = 3000  # away from the 0-999 of the full check and the 1000+ of tests/trainer
TABLE = ("success_rate", "avg_steps", "planner_calls_per_episode")


@pytest.fixture(scope="module")
def planner(tmp_path_factory: pytest.TempPathFactory) -> Iterator[PlannerProcess]:
    with running_planner(tmp_path_factory.mktemp("eval-over-http")) as proc:
        yield proc


def eval_command(out: Path, observability: str, *extra: str) -> list[str]:
    """`lgrl-trainer eval --agent scripted` over ENVS, its --json written to `out`."""
    return [console_script("lgrl-trainer"), "--log-level", "WARNING", "eval", "--agent", "scripted",
            "--env", ",".join(ENVS), "--episodes", str(EPISODES), "--seed", str(SEED),
            "--observability", observability, "--json", str(out), *extra]  # fmt: skip


def run_evals(commands: dict[str, list[str]], outs: dict[str, Path]) -> dict[str, list[dict[str, Any]]]:
    """Run the eval commands side by side (the machine has two cores); their --json rows, one per env."""
    procs = {name: subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for name, cmd in commands.items()}
    rows: dict[str, list[dict[str, Any]]] = {}
    for name, proc in procs.items():
        output, _ = proc.communicate(timeout=300)
        assert proc.returncode == 0, f"{' '.join(commands[name])} failed ({proc.returncode}):\n{output}"
        rows[name] = json.loads(outs[name].read_text())["results"]
        assert [r["env"] for r in rows[name]] == ENVS
    return rows


def all_traces(client: httpx.Client, run_id: str) -> list[dict[str, Any]]:
    """Every trace of a run, newest first, following next_cursor to the end."""
    traces: list[dict[str, Any]] = []
    cursor: str | None = None
    while True:
        params: dict[str, Any] = {"run_id": run_id, "limit": 500, **({"cursor": cursor} if cursor else {})}
        page = client.get("/v1/traces", params=params)
        assert page.status_code == 200, page.text
        body = page.json()
        traces.extend(body["traces"])
        cursor = body["next_cursor"]
        if cursor is None:
            return traces


@pytest.mark.parametrize("observability", ["full", "partial"])
def test_eval_over_http_matches_in_process(planner: PlannerProcess, tmp_path: Path, observability: str) -> None:
    outs = {"local": tmp_path / "local.json", "http": tmp_path / "http.json"}
    rows = run_evals(
        {
            "local": eval_command(outs["local"], observability),
            "http": eval_command(outs["http"], observability, "--planner-url", planner.url),
        },
        outs,
    )
    local, remote = rows["local"], rows["http"]

    for here, there in zip(local, remote):
        assert {k: there[k] for k in TABLE} == {k: here[k] for k in TABLE}, f"{here['env']} {observability}"
        assert here["episodes"] == there["episodes"] == EPISODES
        assert here["planner_errors"] == there["planner_errors"] == 0
        assert here["success_rate"] > 0  # the comparison is of a working planner, not of two failures

    # One trace per planner call of the HTTP run, per env; every one valid, from the rule backend.
    with httpx.Client(base_url=planner.url, timeout=30.0) as client:
        traces = all_traces(client, f"eval-{observability}")
        calls = {r["env"]: round(r["planner_calls_per_episode"] * EPISODES) for r in remote}
        assert Counter(t["env_id"] for t in traces) == Counter(calls)
        assert {t["backend"] for t in traces} == {"rule"}
        assert all(t["valid"] and t["parsed_subgoal"] for t in traces)
        assert {t["world"]["observability"] for t in traces} == {observability}
        assert {t["episode_id"] for t in traces} == {f"seed-{s}" for s in range(SEED, SEED + EPISODES)}
        newest = client.get(f"/v1/traces/{traces[0]['id']}")
        assert newest.status_code == 200 and newest.json() == traces[0]
        runs = {r["run_id"]: r for r in client.get("/v1/runs").json()}
        assert runs[f"eval-{observability}"]["decisions"] == len(traces) == sum(calls.values())
