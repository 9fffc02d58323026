"""Issue 18's refusal path on real processes: a mission the planner cannot read is a 422
`unsupported_mission` naming the forms it knows (single and batch routes, the other items of a
batch still answered), and `lgrl-trainer train` / `eval` refuse such an env before the first step:
exit code 2 and one line on stderr, no run directory written. Every other CLI mistake a user can
make is one line and exit 2 as well.

A real `lgrl-planner serve` on 127.0.0.1 (a free port, a tmp data dir) answers; the trainer runs as
its console script in a subprocess.
"""

from __future__ import annotations

import subprocess
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from lgrl_shared.missions import KNOWN_FORMS
from lgrl_shared.schemas import AgentState, PlanRequest, WorldState
from planner_server import PlannerProcess, console_script, running_planner  # tests/e2e helper

CELLS = ["#####", "#...#", "#...#", "#..G#", "#####"]


def _request(mission: str, episode: str = "ep-0") -> dict:
    world = WorldState(
        env_id="test", mission=mission, step=0, max_steps=50, observability="full", width=5, height=5,
        agent=AgentState(pos=(1, 1), dir="east"), cells=CELLS,
        objects=[{"type": "goal", "pos": (3, 3)}],
    )
    return PlanRequest(run_id="refusal", episode_id=episode, world=world).model_dump(mode="json", exclude_none=True)


@pytest.fixture(scope="module")
def planner(tmp_path_factory: pytest.TempPathFactory) -> Iterator[PlannerProcess]:
    with running_planner(tmp_path_factory.mktemp("unsupported")) as proc:
        yield proc


def test_plan_route_answers_422_unsupported_mission(planner: PlannerProcess) -> None:
    response = httpx.post(f"{planner.url}/v1/plan", json=_request("fly to the moon"), timeout=10)
    assert response.status_code == 422
    body = response.json()
    assert body["error"] == "unsupported_mission" and body["status"] == 422
    assert body["detail"]["mission"] == "fly to the moon"
    assert "unknown mission" in body["detail"]["reason"]
    assert body["detail"]["known_forms"] == list(KNOWN_FORMS)
    # Traced like any failed decision (the trace viewer shows refused missions too).
    traces = httpx.get(f"{planner.url}/v1/traces", params={"run_id": "refusal", "episode_id": "ep-0"}, timeout=10).json()
    assert [t["validation"] for t in traces["traces"]] == ["unsupported_mission"]


def test_batch_refuses_the_item_and_answers_the_others(planner: PlannerProcess) -> None:
    # Playground's mission is empty; the wire wants one character, and the grammar reads none.
    batch = {"requests": [_request("get to the green goal square", "ok"), _request("  ", "empty")]}
    response = httpx.post(f"{planner.url}/v1/plan/batch", json=batch, timeout=10)
    assert response.status_code == 200
    ok, refused = response.json()["responses"]
    assert ok["subgoal"]["text"] == "go to the goal"
    assert refused["error"] == "unsupported_mission" and refused["status"] == 422
    assert "empty" in refused["detail"]["reason"]


def _trainer(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([console_script("lgrl-trainer"), *args], cwd=cwd, capture_output=True, text=True, timeout=300)


def _one_line(result: subprocess.CompletedProcess) -> str:
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.stderr
    return lines[0]


def test_train_and_eval_refuse_an_unplannable_env_up_front(planner: PlannerProcess, tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    line = _one_line(_trainer("train", "--env", "MiniGrid-Playground-v0", "--method", "lgrl", "--frames", "2048",
                              "--planner-url", planner.url, "--run-dir", str(run_dir), cwd=tmp_path))
    assert line.startswith("lgrl-trainer train: MiniGrid-Playground-v0: the planner cannot plan its mission")
    assert not run_dir.exists()
    line = _one_line(_trainer("eval", "--env", "MiniGrid-Playground-v0", "--episodes", "1", "--agent", "scripted",
                              "--planner-url", planner.url, cwd=tmp_path))
    assert "MiniGrid-Playground-v0" in line and "empty" in line


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (("eval", "--env", "MiniGrid-NoSuchEnv-v0"), "unknown env MiniGrid-NoSuchEnv-v0"),
        (("eval", "--env", "KeyCorridorS9R9"), "unknown env KeyCorridorS9R9"),
        (("eval", "--env", "GoToObj", "--checkpoint", "no-such-run"), "is not a run directory"),
        (("eval", "--env", "GoToObj", "--episodes", "0"), "--episodes must be at least 1"),
        (("eval", "--env", "GoToObj", "--observability", "half"), "invalid choice: 'half'"),
        (("train", "--env", "GoToObj", "--frames", "lots"), "invalid int value: 'lots'"),
        (("train", "--env", "GoToObj", "--resume", "--run-dir", "no-such-run"), "is not a run directory"),
        (("train", "--env", "GoToObj", "--method", "lgrl", "--rollout-len", "30"), "not a multiple of recurrence"),
    ],
)
def test_cli_mistakes_are_one_line_and_exit_2(args: tuple[str, ...], says: str, tmp_path: Path) -> None:
    assert says in _one_line(_trainer(*args, cwd=tmp_path))
    assert not (tmp_path / "runs").exists()
