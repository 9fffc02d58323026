"""The real `lgrl-trainer train` command end to end: PPO learns DoorKey-5x5 (base), and the subgoal
methods train with the in-process LocalPlanner and with the planner service over HTTP."""

from __future__ import annotations

import csv
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

TRAINER = [sys.executable, "-m", "lgrl_trainer.cli", "train", "--no-tensorboard"]


def _rows(run_dir: Path) -> list[dict]:
    with open(run_dir / "log.csv") as f:
        return list(csv.DictReader(f))


def _train(args: list[str], timeout: float) -> subprocess.CompletedProcess:
    out = subprocess.run(TRAINER + args, capture_output=True, timeout=timeout)
    assert out.returncode == 0, out.stderr.decode()[-3000:]
    return out


def test_base_learns_doorkey_5x5_within_300k_frames(tmp_path: Path) -> None:
    # Default settings (paper PPO hyperparameters, 16 envs x 128 steps, concurrent collector);
    # the run stops as soon as the rolling success over 200 episodes reaches 0.9.
    run_dir = tmp_path / "doorkey"
    _train(["--env", "MiniGrid-DoorKey-5x5-v0", "--method", "base", "--frames", "300000", "--seed", "1",
            "--target-success", "0.9", "--run-dir", str(run_dir)], timeout=1500)
    rows = _rows(run_dir)
    best = max(float(r["charts/success_rate"]) for r in rows)
    assert best >= 0.9, f"best rolling success {best:.3f} after {rows[-1]['frames']} frames"
    assert int(rows[-1]["frames"]) <= 300_000


@pytest.mark.parametrize("method", ["lgrl", "reasoning-only", "no-guidance"])
def test_subgoal_methods_train_with_the_local_planner_on_mixed_tasks(tmp_path: Path, method: str) -> None:
    run_dir = tmp_path / method
    out = _train(["--env", "UnlockPickup,GoToObject", "--env-weights", "1,3", "--method", method, "--num-envs", "8",
                  "--rollout-len", "64", "--frames", "1536", "--no-concurrent", "--run-dir", str(run_dir)], timeout=300)
    assert b"LocalPlanner" in out.stderr
    rows = _rows(run_dir)
    assert [int(r["update"]) for r in rows] == [1, 2, 3]
    assert all(int(r["planner/calls"]) > 0 and int(r["planner/errors"]) == 0 for r in rows)
    # one batch per vector step that has boundaries, almost never a second round
    assert all(float(r["planner/requests_per_vector_step"]) <= 1.1 for r in rows)
    assert float(rows[-1]["charts/subgoals_per_episode"]) > 0
    # Each env is logged on its own too. Episodes add up; while the overall window is not full
    # (200 episodes), no env's is either, and the overall figures are the episode-weighted mean
    # of the per-env ones.
    envs = ("MiniGrid-UnlockPickup-v0", "MiniGrid-GoToObject-6x6-N2-v0")
    counts = [{e: int(r[f"env/{e}/episodes"]) for e in envs} for r in rows]
    assert [sum(n.values()) for n in counts] == [int(r["charts/episodes"]) for r in rows]
    early = [(r, n) for r, n in zip(rows, counts) if int(r["charts/episodes"]) <= 200]
    assert early
    for r, n in early:
        for metric in ("success_rate", "return", "episode_length"):
            # an env with no episodes yet has blank means
            assert all((r[f"env/{e}/{metric}"] == "") == (n[e] == 0) for e in envs)
            weighted = sum(n[e] * float(r[f"env/{e}/{metric}"]) for e in envs if n[e]) / max(sum(n.values()), 1)
            assert weighted == pytest.approx(float(r[f"charts/{metric}"]))
    assert int(rows[-1][f"env/{envs[1]}/episodes"]) > 0

    # The trained policy evaluates through `lgrl-trainer eval --checkpoint`, subgoals from the planner.
    out_json = tmp_path / "eval.json"
    ev = subprocess.run([sys.executable, "-m", "lgrl_trainer.cli", "eval", "--checkpoint", str(run_dir), "--env", "MiniGrid-GoToObject-6x6-N2-v0",
                         "--episodes", "5", "--json", str(out_json)], capture_output=True, timeout=300)
    assert ev.returncode == 0, ev.stderr.decode()[-3000:]
    result = json.loads(out_json.read_text())
    text = json.dumps(result)
    for key in ("success_rate", "avg_steps", "episodes"):
        assert key in text
    assert b"success" in ev.stdout


@pytest.mark.parametrize("weighting", ["even", "deficit"])
def test_curriculum_rehearsal_keeps_playing_left_stages_and_resumes(tmp_path: Path, weighting: str) -> None:
    # The stage budget promotes GoToDoor after the first update; from then on half of the 8
    # slots keep playing it (with one stage left, both weightings give it all of them), and each
    # stage is logged on its own window.
    run_dir = tmp_path / "rehearsal"
    common = ["--curriculum", "GoToDoor,GoToObject", "--curriculum-stage-frames", "512", "--curriculum-rehearsal", "0.5",
              "--curriculum-rehearsal-weighting", weighting, "--curriculum-final-threshold", "0.99",
              "--entropy-coef-env", "GoToDoor=0.001", "--method", "lgrl", "--num-envs", "8", "--rollout-len", "64", "--no-concurrent", "--save-every", "1",
              "--run-dir", str(run_dir)]
    out = _train([*common, "--frames", "2048"], timeout=300)
    assert b"by frames; slots MiniGrid-GoToDoor-5x5-v0 4, MiniGrid-GoToObject-6x6-N2-v0 4" in out.stderr
    settings = json.loads((run_dir / "run.json").read_text())["settings"]
    assert (settings["curriculum_rehearsal"], settings["curriculum_rehearsal_weighting"]) == (0.5, weighting)
    assert settings["curriculum_final_threshold"] == 0.99
    assert settings["ppo"]["entropy_coef_env"] == {"MiniGrid-GoToDoor-5x5-v0": 0.001}
    import torch

    extra = torch.load(run_dir / "checkpoint.pt", weights_only=False)["extra"]
    assert (extra["curriculum_rehearsal"], extra["curriculum_rehearsal_weighting"]) == (0.5, weighting)
    door, obj = "env/MiniGrid-GoToDoor-5x5-v0/episodes", "env/MiniGrid-GoToObject-6x6-N2-v0/episodes"
    rows = _rows(run_dir)
    assert [int(r["charts/stage"]) for r in rows] == [1, 1, 1, 1]
    assert int(rows[-1][obj]) > 0
    # GoToDoor episodes go on ending long after the promotion: the rehearsal slots.
    assert int(rows[-1][door]) > int(rows[1][door]) > 0
    _train(["--resume", "--frames", "3072", "--run-dir", str(run_dir), "--no-concurrent"], timeout=300)
    rows = _rows(run_dir)
    assert len(rows) == 6 and int(rows[-1][door]) > int(rows[3][door])
    assert json.loads((run_dir / "run.json").read_text())["settings"]["ppo"]["entropy_coef_env"] == {"MiniGrid-GoToDoor-5x5-v0": 0.001}


def test_curriculum_train_on_trains_past_the_final_threshold_and_is_given_on_resume(tmp_path: Path) -> None:
    # Empty-5x5 is solved by chance often enough that a window of 5 at 0.2 fills and passes
    # within two updates: the run ends there, unless --curriculum-train-on, given on resume,
    # has its last stage train on to the budget.
    run_dir = tmp_path / "on"
    common = ["--curriculum-window", "5", "--curriculum-threshold", "0.2", "--num-envs", "8", "--rollout-len", "64",
              "--no-concurrent", "--run-dir", str(run_dir)]
    out = _train(["--curriculum", "MiniGrid-Empty-5x5-v0", "--method", "base", "--frames", "4096", *common], timeout=300)
    assert b"curriculum finished at 1024 frames\n" in out.stderr
    assert len(_rows(run_dir)) == 2
    out = _train(["--resume", "--frames", "3072", "--curriculum-train-on", *common], timeout=300)
    assert b"training on to 3072 (--curriculum-train-on)" in out.stderr
    assert [int(r["frames"]) for r in _rows(run_dir)] == [512, 1024, 1536, 2048, 2560, 3072]
    assert json.loads((run_dir / "run.json").read_text())["settings"]["curriculum_train_on"] is False  # as it was made


@pytest.mark.parametrize("flags,message", [
    (["--env", "GoToDoor", "--curriculum-rehearsal", "0.3"], b"--curriculum-rehearsal needs a --curriculum"),
    (["--curriculum", "GoToDoor,GoToObject", "--curriculum-rehearsal-weighting", "deficit"],
     b"--curriculum-rehearsal-weighting deficit needs a --curriculum-rehearsal share above 0"),
    (["--env", "GoToDoor", "--entropy-coef-env", "GoToObject=0.001"], b"--entropy-coef-env names MiniGrid-GoToObject-6x6-N2-v0, which this run does not play"),
    (["--env", "GoToDoor", "--entropy-coef-env", "GoToDoor"], b"expected ENV=NUMBER, got 'GoToDoor'"),
    (["--env", "GoToDoor", "--entropy-coef-env", "GoToDoor=-1"], b"--entropy-coef-env coefficients must be >= 0"),
])
def test_bad_settings_are_refused_in_one_line(tmp_path: Path, flags: list[str], message: bytes) -> None:
    out = subprocess.run(TRAINER + [*flags, "--run-dir", str(tmp_path / "r")], capture_output=True, timeout=120)
    assert out.returncode == 2
    assert message in out.stderr and b"Traceback" not in out.stderr
    assert not (tmp_path / "r").exists()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture()
def planner_url(tmp_path: Path):
    port = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "lgrl_planner.cli", "serve", "--port", str(port), "--data-dir", str(tmp_path / "planner")],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        for _ in range(300):
            try:
                if httpx.get(url + "/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if proc.poll() is not None:
                raise AssertionError(f"planner exited: {proc.stderr.read().decode()[-2000:]}")
            time.sleep(0.2)
        yield url
    finally:
        proc.terminate()
        proc.wait(timeout=20)


def test_lgrl_trains_with_the_planner_service(tmp_path: Path, planner_url: str) -> None:
    run_dir = tmp_path / "http"
    _train(["--env", "GoToObject", "--method", "lgrl", "--num-envs", "8", "--rollout-len", "64", "--frames", "1024",
            "--planner-url", planner_url, "--run-dir", str(run_dir)], timeout=300)
    rows = _rows(run_dir)
    assert len(rows) == 2 and all(int(r["planner/calls"]) > 0 for r in rows)
    run_id = json.loads((run_dir / "run.json").read_text())["run_id"]
    runs = httpx.get(planner_url + "/v1/runs", timeout=10).json()
    assert run_id in json.dumps(runs)


@pytest.mark.parametrize("concurrent", ["--concurrent", "--no-concurrent"])
def test_unreachable_planner_past_its_deadline_checkpoints_and_exits_non_zero(tmp_path: Path, concurrent: str) -> None:
    run_dir = tmp_path / "down"
    url = f"http://127.0.0.1:{_free_port()}"  # nothing listens there
    out = subprocess.run(TRAINER + ["--env", "GoToObject", "--method", "lgrl", "--num-envs", "8", "--rollout-len", "32",
                                    "--frames", "1024", "--planner-url", url, "--planner-deadline", "1", concurrent,
                                    "--run-dir", str(run_dir)], capture_output=True, timeout=300)
    assert out.returncode == 3, out.stderr.decode()[-3000:]
    assert (run_dir / "checkpoint.pt").exists()
    assert b"--resume" in out.stderr and url.encode() in out.stderr
