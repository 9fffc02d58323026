"""The experiment drivers (lgrl_trainer.tools.experiments) on tiny budgets: the real commands, a real
planner process, real training and evaluation subprocesses; checks the plumbing, the resume /
skip rules and the shape of what lands under results/, never the numbers."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from lgrl_trainer.tools.experiments import command, convergence
from lgrl_trainer.tools.experiments.keycorridor import stage_summary, write_keycorridor_table
from lgrl_trainer.tools.experiments.settings import PAPER_TABLE2, RETENTION_ENVS, TABLE2_ENVS, ExperimentError

DRIVER = [sys.executable, "-m", "lgrl_trainer.experiments", "--log-level", "INFO"]


def _drive(tmp_path: Path, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    cmd = [*DRIVER, *args, "--small", "--results-dir", str(tmp_path / "results"), "--runs-dir", str(tmp_path / "runs")]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, out.stderr[-4000:]
    return out


def _json(path: Path) -> dict:
    return json.loads(path.read_text())


def test_keycorridor_then_robustness_end_to_end(tmp_path: Path) -> None:
    res, runs = tmp_path / "results", tmp_path / "runs"
    # 1 update of 256 frames, then a larger budget: the run resumes and its evaluations are redone.
    _drive(tmp_path, "keycorridor", "--methods", "lgrl", "--frames", "256", "--episodes", "2")
    first = _json(res / "keycorridor" / "eval" / "lgrl_KeyCorridorS3R3_rule.json")
    assert first["frames_trained"] == 256
    _drive(tmp_path, "keycorridor", "--methods", "lgrl", "--frames", "512", "--episodes", "2")

    run_dir = runs / "keycorridor" / "lgrl"
    assert _json(run_dir / "run.json")["settings"]["curriculum"][-1] == "MiniGrid-KeyCorridorS3R3-v0"
    assert _json(run_dir / "done.json")["frames_trained"] == 512
    log_csv = (res / "keycorridor" / "lgrl.csv").read_text().splitlines()
    assert log_csv[0].startswith("update,frames,") and [ln.split(",")[0] for ln in log_csv[1:]] == ["1", "2"]

    evals = sorted(p.name for p in (res / "keycorridor" / "eval").glob("*.json"))
    table2 = [f"lgrl_{env}_{b}.json" for env in TABLE2_ENVS for b in ("rule", "noisy-rule")]
    assert evals == sorted(table2 + [f"lgrl_{stage}_rule.json" for stage in ("GoToDoor", "GoToObject")])
    for short, env_id in RETENTION_ENVS.items():
        e = _json(res / "keycorridor" / "eval" / f"lgrl_{short}_rule.json")
        assert (e["env"], e["episodes"], e["backend"], e["retention"], e["frames_trained"]) == (env_id, 2, "rule", True, 512)
    for short, env_id in TABLE2_ENVS.items():
        for backend in ("rule", "noisy-rule"):
            e = _json(res / "keycorridor" / "eval" / f"lgrl_{short}_{backend}.json")
            assert (e["env"], e["episodes"], e["backend"], e["method"], e["frames_trained"]) == (env_id, 2, backend, "lgrl", 512)
            assert 0.0 <= e["success_rate"] <= 1.0 and e["avg_steps"] > 0 and len(e["ci95"]) == 2
            assert e.get("noisy_error_rate") == (0.2 if backend == "noisy-rule" else None)

    table = _json(res / "keycorridor" / "table.json")
    assert len(table["ours"]) == 6 and [r["env"] for r in table["retention"]] == ["GoToDoor", "GoToObject"] and table["paper"]["KeyCorridorS3R3"]["lgrl"] == {"success_rate": 0.974, "avg_steps": 79.78}
    assert table["budget"]["frames_per_run"] == 512 and table["budget"]["runs"][0]["done"]
    assert table["budget"]["runs"][0]["stages"][0]["env"] == "MiniGrid-GoToDoor-5x5-v0"
    md = (res / "keycorridor" / "table.md").read_text()
    assert "| lgrl | 0.974 / 79.78 |" in md and "| base | 0.925 / 97.26 | - | - |" in md
    assert "| method | GoToDoor (MiniGrid-GoToDoor-5x5-v0) | GoToObject (MiniGrid-GoToObject-6x6-N2-v0) |" in md
    for name in ("return.png", "success.png", "return.csv", "status.json"):
        assert (res / "keycorridor" / name).stat().st_size > 0

    # A rerun with everything done starts nothing (no planner, no trainer) and rewrites no result.
    stamps = {p: p.stat().st_mtime_ns for p in (res / "keycorridor" / "eval").glob("*.json")}
    t0 = time.monotonic()
    again = _drive(tmp_path, "keycorridor", "--methods", "lgrl", "--frames", "512", "--episodes", "2")
    assert "planner at" not in again.stderr and "done, skipped" in again.stderr
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert time.monotonic() - t0 < 60
    assert "all runs and evaluations done" in again.stderr

    # An evaluation missing: publishing says so, and does not claim the experiment is done.
    (res / "keycorridor" / "eval" / "lgrl_GoToDoor_rule.json").unlink()
    published = _drive(tmp_path, "keycorridor", "--publish-only", "--methods", "lgrl", "--frames", "512", "--episodes", "2")
    assert "evaluations not done: eval/lgrl/retention" in published.stderr and "all runs" not in published.stderr

    # Robustness evaluates that lgrl agent with noisy-rule; at error rate 0 it is the rule planner.
    _drive(tmp_path, "robustness", "--error-rates", "0,0.4", "--episodes", "2")
    rob = _json(res / "robustness" / "table.json")
    assert [r["error_rate"] for r in rob["rows"]] == [0.0, 0.4] and all(r["frames_trained"] == 512 for r in rob["rows"])
    zero = _json(res / "robustness" / "eval" / "lgrl_KeyCorridorS3R3_noisy-rule-0.json")
    rule = _json(res / "keycorridor" / "eval" / "lgrl_KeyCorridorS3R3_rule.json")
    assert (zero["success_rate"], zero["avg_steps"]) == (rule["success_rate"], rule["avg_steps"])
    assert "| 0.4 |" in (res / "robustness" / "table.md").read_text()

    # make table's check: each rate re-made through its own planner; a changed figure is named.
    assert "every figure re-made" in _drive(tmp_path, "robustness", "--check", "--error-rates", "0,0.4", "--episodes", "2").stderr
    noisy = res / "robustness" / "eval" / "lgrl_KeyCorridorS3R3_noisy-rule-0.4.json"
    noisy.write_text(json.dumps({**_json(noisy), "avg_steps": _json(noisy)["avg_steps"] + 1}))
    cmd = [*DRIVER, "robustness", "--check", "--error-rates", "0,0.4", "--small", "--results-dir", str(res), "--runs-dir", str(runs)]
    changed = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    errors = [line for line in changed.stderr.splitlines() if " ERROR " in line]
    assert changed.returncode == 1 and len(errors) == 1 and f"{noisy.name}: avg_steps" in errors[0], changed.stderr[-2000:]


def test_robustness_needs_the_keycorridor_agent(tmp_path: Path) -> None:
    cmd = [*DRIVER, "robustness", "--small", "--results-dir", str(tmp_path / "r"), "--runs-dir", str(tmp_path / "x")]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "run the keycorridor experiment first" in out.stderr


def test_convergence_plans_every_task_method_and_seed(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    # An empty runs dir: the repository's own runs/ may hold finished runs, which a plan skips.
    assert command.main(["convergence", "--dry-run", "--methods", "base,lgrl", "--runs-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    cmds = [c for c in out if " train " in c]
    assert len(cmds) == 2 * 2 * 3  # tasks x methods x default seeds
    evals = [c for c in out if " eval " in c]  # each mixed run, on each of its envs alone
    assert len(evals) == 2 * 3 and all("--env MiniGrid-UnlockPickup-v0,MiniGrid-GoToObject-6x6-N2-v0 " in c for c in evals)
    assert out.index(next(c for c in evals if "mixed/lgrl/seed2" in c)) == out.index(mixed_train := next(
        c for c in cmds if "mixed/lgrl/seed2" in c)) + 1  # queued right after its training run
    assert "--backend rule" in evals[0] and evals[0].endswith("--batch 32") and mixed_train
    mixed = [c for c in cmds if f"{tmp_path}/convergence/mixed/lgrl/seed2" in c]
    assert len(mixed) == 1
    assert "--env MiniGrid-UnlockPickup-v0,MiniGrid-GoToObject-6x6-N2-v0 --env-weights 1,3" in mixed[0]
    assert "--frames 2000000" in mixed[0] and "--seed 2" in mixed[0]


def test_mixed_convergence_evaluates_each_run_on_each_env_alone(tmp_path: Path) -> None:
    res = tmp_path / "results" / "convergence" / "mixed"
    _drive(tmp_path, "convergence", "--tasks", "mixed", "--methods", "lgrl", "--seeds", "1", "--frames", "256", "--episodes", "2")
    for short, env_id in convergence.MIXED_EVAL_ENVS.items():
        e = _json(res / "eval" / f"lgrl_seed1_{short}.json")
        assert (e["env"], e["episodes"], e["backend"], e["task"], e["train_seed"], e["frames_trained"], e["batch"]) == (
            env_id, 2, "rule", "mixed", "seed1", 256, convergence.MIXED_EVAL_BATCH)
    run = _json(res / "summary.json")["methods"]["lgrl"]["runs"][0]
    assert set(run["eval"]) == {"UnlockPickup", "GoToObject"} and run["eval"]["GoToObject"]["episodes"] == 2
    assert _json(res / "summary.json")["methods"]["lgrl"]["mean_eval"]["GoToObject"]["seeds"] == 1
    md = (res / "summary.md").read_text()
    assert "| UnlockPickup eval | GoToObject eval |" in md and "| lgrl | 1 | 256 |" in md
    assert "| UnlockPickup eval, mean (seeds) | GoToObject eval, mean (seeds) |" in md
    assert "Rolling success at 0.5M / 1M / 1.5M / 2M frames" in md and "Wall time, all runs:" in md


def test_success_at_reads_the_last_update_at_or_before_the_frames() -> None:
    rows = [{"frames": str(f), "charts/success_rate": str(v)} for f, v in [(2048, 0.1), (4096, 0.4), (6144, 0.7)]]
    assert [convergence.success_at(rows, f) for f in (2047, 2048, 5000, 6144, 6145)] == [None, 0.1, 0.4, 0.7, None]
    assert convergence.success_at([], 1) is None


def test_mean_evals_average_each_env_over_the_seeds_evaluated_on_it() -> None:
    runs = [{"eval": {"UnlockPickup": {"success_rate": 0.25, "avg_steps": 200.0},
                      "GoToObject": {"success_rate": 0.5, "avg_steps": 10.0}}},
            {"eval": {"GoToObject": {"success_rate": 1.0, "avg_steps": 4.0}}},
            {}]  # not evaluated yet
    assert convergence.mean_evals(runs) == {
        "UnlockPickup": {"seeds": 1, "success_rate": 0.25, "avg_steps": 200.0},
        "GoToObject": {"seeds": 2, "success_rate": 0.75, "avg_steps": 7.0}}
    assert convergence.mean_evals([{}]) == {}


def test_keycorridor_plans_the_curriculum_with_its_stage_budget(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert command.main(["keycorridor", "--dry-run", "--runs-dir", str(tmp_path), "--results-dir", str(tmp_path / "r")]) == 0
    cmds = [c for c in capsys.readouterr().out.strip().splitlines() if " train " in c]
    assert len(cmds) == 4  # one curriculum run per method
    for c in cmds:
        assert "--curriculum GoToDoor,GoToObject,KeyCorridorS3R1,KeyCorridorS3R2,KeyCorridorS3R3" in c
        assert "--curriculum-threshold 0.95 --curriculum-stage-frames 2000000" in c and "--frames 10000000" in c


def test_eval_batch_reaches_every_evaluation(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    args = ["--dry-run", "--runs-dir", str(tmp_path), "--results-dir", str(tmp_path / "r")]
    assert command.main(["keycorridor", *args]) == 0
    evals = [c for c in capsys.readouterr().out.splitlines() if " eval " in c]
    assert len(evals) == 4 * 3 and not any("--batch" in c for c in evals)  # Table 2's: one episode at a time
    assert command.main(["keycorridor", *args, "--eval-batch", "16"]) == 0
    evals = [c for c in capsys.readouterr().out.splitlines() if " eval " in c]
    assert len(evals) == 4 * 3 and all(c.endswith("--batch 16") for c in evals)
    assert command.main(["keycorridor", *args, "--eval-batch", "0"]) == 2
    assert "--eval-batch must be at least 1" in capsys.readouterr().err


def _eval_json(path: Path, env: str, success: float, steps: float, rate: float | None = None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {"env": env, "episodes": 1000, "success_rate": success, "avg_steps": steps, "ci95": [0.0, 1.0], "frames_trained": 10}
    if rate is not None:
        data["noisy_error_rate"] = rate
    path.write_text(json.dumps(data))


def test_keycorridor_table_against_the_paper(tmp_path: Path) -> None:
    ev = tmp_path / "eval"
    _eval_json(ev / "lgrl_KeyCorridorS3R3_rule.json", TABLE2_ENVS["KeyCorridorS3R3"], 0.98, 75.0)
    _eval_json(ev / "lgrl_UnlockPickup_rule.json", TABLE2_ENVS["UnlockPickup"], 0.8, 40.0)
    _eval_json(ev / "lgrl_UnlockPickup_noisy-rule.json", TABLE2_ENVS["UnlockPickup"], 0.7, 50.0, rate=0.2)
    table = write_keycorridor_table(tmp_path, noisy_error_rate=0.3)
    by_env = {t["env"]: t for t in table["lgrl_vs_paper"]}
    assert by_env["KeyCorridorS3R3"]["beats_paper"] is True
    assert by_env["KeyCorridorS3R3"]["success_gap"] == pytest.approx(0.006) and by_env["KeyCorridorS3R3"]["steps_gap"] == pytest.approx(-4.78)
    assert by_env["UnlockPickup"]["beats_paper"] is False
    assert by_env["UnlockPickup"]["success_gap"] == pytest.approx(-0.071) and by_env["UnlockPickup"]["steps_gap"] == pytest.approx(6.33)
    assert by_env["GoToObj"]["ours_success"] is None
    assert table["noisy_error_rate"] == 0.2  # the evaluations' own rate wins over the default
    md = (tmp_path / "table.md").read_text()
    assert "| lgrl | 0.974 / 79.78 | 0.980 / 75.00 | - | 1.000 / 5.76 | - | - | 0.871 / 33.67 | 0.800 / 40.00 | 0.700 / 50.00 |" in md
    assert "| KeyCorridorS3R3 | 0.974 / 79.78 | 0.980 / 75.00 | +0.006 | -4.78 | yes |" in md
    assert PAPER_TABLE2["GoToObj"]["lgrl"] == (1.0, 5.76)
    assert "first stages" not in md and table["retention"] == []  # no retention JSON: no section

    _eval_json(ev / "base_GoToObject_rule.json", RETENTION_ENVS["GoToObject"], 0.25, 12.5)
    table = write_keycorridor_table(tmp_path, noisy_error_rate=0.2)
    assert [(r["method"], r["env"], r["success_rate"]) for r in table["retention"]] == [("base", "GoToObject", 0.25)]
    assert "| base | - | 0.250 / 12.50 |" in (tmp_path / "table.md").read_text()
    assert "| base | 0.925 / 97.26 | - |" in (tmp_path / "table.md").read_text()  # Table 2 rows unchanged

    _eval_json(ev / "lgrl_KeyCorridorS3R3_noisy-rule.json", TABLE2_ENVS["KeyCorridorS3R3"], 0.9, 90.0, rate=0.4)
    with pytest.raises(ExperimentError, match="mixes noisy-rule error rates"):
        write_keycorridor_table(tmp_path, noisy_error_rate=0.2)


def _log_row(frames: int, episodes: int, success: float) -> dict[str, str]:
    return {"frames": str(frames), "charts/episodes": str(episodes), "charts/success_rate": str(success)}


def test_frames_to_success_waits_for_a_full_window() -> None:
    rows = [_log_row(2048, 1, 1.0), _log_row(4096, 150, 0.6), _log_row(6144, 200, 0.55), _log_row(8192, 260, 0.92),
            _log_row(10240, 300, 0.85)]
    # 1.0 on one episode does not count; the first full-window crossing does, and is not undone.
    assert convergence.frames_to_success(rows, 0.5) == 6144
    assert convergence.frames_to_success(rows, 0.9) == 8192
    assert convergence.frames_to_success(rows, 0.95) is None
    assert convergence.frames_to_success(rows, 0.5, window=100) == 4096


def test_stage_summary_counts_a_stage_once_the_window_is_its_own() -> None:
    def row(env: str, frames: int, eps: int, success: float, elapsed: float) -> dict[str, str]:
        return {"charts/env": env, "frames": str(frames), "charts/episodes": str(eps),
                "charts/success_rate": str(success), "time/elapsed_s": str(elapsed)}

    rows = [
        row("A", 10, 3, 0.5, 1), row("A", 20, 5, 1.0, 2), row("A", 30, 8, 0.5, 3),
        row("B", 40, 10, 0.5, 4),  # the update that promoted B in: 0.5 < 0.9, so A left by its budget
        row("B", 50, 12, 0.9, 5),  # episodes of A still in the window, from here on 2 x 2 must end
        row("B", 60, 14, 0.8, 6), row("B", 70, 16, 0.25, 7),
        row("B", 80, 17, 1.0, 0.5),  # resumed: the window starts empty again
        row("B", 90, 20, 0.5, 1.5),
        row("C", 100, 22, 0.95, 2.5),  # promoted by the threshold
    ]
    stages = stage_summary(rows, threshold=0.9, window=2)
    assert stages == [
        {"env": "A", "first_frames": 10, "last_frames": 30, "best_success": 1.0, "final_success": 0.5, "left_by": "stage budget"},
        {"env": "B", "first_frames": 40, "last_frames": 90, "best_success": 0.5, "final_success": 0.5, "left_by": "threshold"},
        {"env": "C", "first_frames": 100, "last_frames": 100, "best_success": None, "final_success": None, "left_by": "end"},
    ]


def test_publish_only_writes_results_from_unfinished_runs_and_trains_nothing(tmp_path: Path) -> None:
    res, runs = tmp_path / "results", tmp_path / "runs"
    _drive(tmp_path, "convergence", "--tasks", "unlockpickup", "--methods", "base", "--seeds", "1", "--frames", "256")
    run_dir = runs / "convergence" / "unlockpickup" / "base" / "seed1"
    # As if the run were still training: not done, and halfway through writing its next row.
    (run_dir / "done.json").unlink()
    log_csv = run_dir / "log.csv"
    with log_csv.open("a") as f:
        f.write("2,512,0,MiniGrid-Unlo")
    before = log_csv.read_bytes()
    for p in (res / "convergence").rglob("*.*"):
        p.unlink()

    out = _drive(tmp_path, "convergence", "--publish-only", "--tasks", "unlockpickup", "--methods", "base", "--seeds", "1",
                 "--frames", "256")
    assert "planner at" not in out.stderr and "runs not finished: convergence/unlockpickup/base/seed1" in out.stderr
    assert log_csv.read_bytes() == before and not (run_dir / "done.json").exists()
    published = (res / "convergence" / "unlockpickup" / "base_seed1.csv").read_text().splitlines()
    assert [ln.split(",")[0] for ln in published[1:]] == ["1"]  # the half-written row is left out
    for name in ("success.png", "return.png", "summary.json", "summary.md"):
        assert (res / "convergence" / "unlockpickup" / name).stat().st_size > 0
    assert "| base | 1 | 256 (training) |" in (res / "convergence" / "unlockpickup" / "summary.md").read_text()
    status = _json(res / "convergence" / "status.json")
    assert [r["done"] for r in status["runs"]] == [False]


def test_publish_only_is_refused_where_there_is_nothing_to_publish(tmp_path: Path) -> None:
    cmd = [*DRIVER, "robustness", "--publish-only", "--results-dir", str(tmp_path / "r"), "--runs-dir", str(tmp_path / "x")]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "--publish-only is an option of keycorridor, convergence and transfer" in out.stderr


def test_transfer_plans_the_tuned_protocol_into_the_published_agents(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    args = ["transfer", "--dry-run", "--runs-dir", str(tmp_path), "--results-dir", str(tmp_path / "r")]
    assert command.main(args) == 0
    out = capsys.readouterr().out.splitlines()
    trains = [c for c in out if " train " in c]
    agents = tmp_path / "r" / "agents" / "keycorridor-tuned"
    assert [c.split("--run-dir ")[1].split()[0] for c in trains] == [
        str(agents / n) for n in ("lgrl-s1", "lgrl-s2", "lgrl-s3", "base-s1", "reasoning-only-s1", "no-guidance-s1")]
    for c in trains:
        assert "--curriculum GoToDoor,GoToObject,KeyCorridorS3R1,KeyCorridorS3R2,KeyCorridorS3R3 " in c
        assert "--lr 1e-3 --text-fusion film --entropy-coef-env GoToDoor=0.001,GoToObject=0.001 --curriculum-rehearsal 0.25" in c
        assert "UnlockPickup" not in c and "GoToObj " not in c
    evals = [c for c in out if " eval " in c]
    assert len(evals) == 6 * 3 and all(c.endswith("--batch 32") for c in evals)


@pytest.mark.parametrize("frames, expected", [(None, "6000000"), ("400000", "400000")])
def test_transfer_larger_protocol_plans_the_whole_curriculum_on_its_own_budget(
        capsys: pytest.CaptureFixture[str], tmp_path: Path, frames: str | None, expected: str) -> None:
    args = ["transfer", "--protocol", "larger", "--methods", "lgrl", "--dry-run", "--runs-dir", str(tmp_path),
            "--results-dir", str(tmp_path / "r"), *(["--frames", frames] if frames else [])]
    assert command.main(args) == 0
    trains = [c for c in capsys.readouterr().out.splitlines() if " train " in c]
    assert len(trains) == 3
    for c in trains:
        assert ("--curriculum GoToDoor,GoToObject,KeyCorridorS3R1,KeyCorridorS3R2,KeyCorridorS3R3,KeyCorridorS4R3,"
                "KeyCorridorS5R3,KeyCorridorS6R3 ") in c
        assert f"--frames {expected} " in c and "--curriculum-rehearsal-after-frames 300000" in c
        assert str(tmp_path / "r" / "agents" / "keycorridor-larger") in c and "UnlockPickup" not in c


def test_transfer_fine_protocol_plans_its_own_agents_and_tables(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    args = ["transfer", "--protocol", "fine", "--methods", "lgrl", "--dry-run", "--runs-dir", str(tmp_path),
            "--results-dir", str(tmp_path / "r")]
    assert command.main(args) == 0
    out = capsys.readouterr().out.splitlines()
    trains = [c for c in out if " train " in c]
    assert len(trains) == 3 and all(str(tmp_path / "r" / "agents" / "keycorridor-fine") in c for c in trains)
    assert all(c.count("--door-subgoals all --approach-subgoals") == 1 and "--curriculum-rehearsal-weighting deficit" in c
               for c in trains)
    evals = [c for c in out if " eval " in c]
    assert evals and all(str(tmp_path / "r" / "keycorridor" / "fine" / "eval") in c for c in evals)
