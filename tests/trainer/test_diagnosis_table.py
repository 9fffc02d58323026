"""The diagnosis summary: rewriting it on a machine without the runs keeps what was stored."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lgrl_trainer.tools import diagnosis
from lgrl_trainer.tools.diagnosis import Diagnostic, Job


@pytest.fixture
def dirs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setattr(diagnosis, "RUNS", tmp_path / "runs")
    monkeypatch.setattr(diagnosis, "RESULTS", tmp_path / "results")
    return tmp_path


def _stored(name: str, seed: int, frames: int) -> dict:
    return {"name": name, "question": "q", "seed": seed, "args": [], "frames": frames, "budget": frames,
            "done": True, "final_rolling_success": 0.9, "frames_to_0.5": 1024, "frames_to_0.9": 2048, "final_env_success": {"GoToDoor": 0.5},
            "evals": {"GoToDoor": {"success_rate": 0.5, "avg_steps": 7.0, "ci95": [0.43, 0.57]}}}


def test_missing_run_keeps_its_stored_row_and_present_run_is_read_from_disk(dirs: Path) -> None:
    gone, here = Job(Diagnostic("gone", "q", (), 4096), 1), Job(Diagnostic("here", "q", (), 4096), 1)
    (dirs / "results").mkdir()
    stored = {"eval_episodes": 200, "runs": [_stored("gone", 1, 4096), _stored("here", 1, 4096)]}
    (dirs / "results" / "diagnosis.json").write_text(json.dumps(stored))
    here.run_dir.mkdir(parents=True)
    (here.run_dir / "log.csv").write_text("frames,charts/episodes,charts/success_rate,env/MiniGrid-GoToDoor-5x5-v0/episodes,env/MiniGrid-GoToDoor-5x5-v0/success_rate,env/X-v0/episodes,env/X-v0/success_rate\n512,150,0.25,150,0.25,0,\n1024,300,0.75,300,0.75,0,\n")

    diagnosis.write_table([gone, here])

    rows = {r["name"]: r for r in json.loads((dirs / "results" / "diagnosis.json").read_text())["runs"]}
    assert rows["gone"] == _stored("gone", 1, 4096)
    assert rows["here"]["frames"] == 1024 and rows["here"]["final_rolling_success"] == 0.75
    assert rows["here"]["done"] is False and rows["here"]["evals"] == {}
    table = (dirs / "results" / "diagnosis_table.md").read_text()
    assert "| gone | 1 | 4,096 | 0.900 | GoToDoor 0.50 | 1024 / 2048 | GoToDoor 0.500 / 7.0 |" in table
    assert "| here | 1 | 1,024 (training) | 0.750 | GoToDoor 0.75 | 1024 / - | - |" in table


def test_corrupt_summary_is_refused_not_overwritten(dirs: Path) -> None:
    (dirs / "results").mkdir()
    (dirs / "results" / "diagnosis.json").write_text("{not json")
    with pytest.raises(SystemExit, match="not a diagnosis summary"):
        diagnosis.write_table([Job(Diagnostic("x", "q", (), 4096), 1)])
    assert (dirs / "results" / "diagnosis.json").read_text() == "{not json"


def test_a_continuing_run_starts_as_a_copy_of_its_finished_source_less_its_marks(dirs: Path,
                                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    src = Diagnostic("src", "q", ("--env", "GoToDoor"), 4096)
    cont = Diagnostic("cont", "q", ("--curriculum-train-on",), 8192, continues="src")
    monkeypatch.setattr(diagnosis, "DIAGNOSTICS", (src, cont))
    job = Job(cont, 2)
    with pytest.raises(RuntimeError, match="cont-s2 continues src-s2, which has not finished training"):
        job.copy_source()
    assert not job.run_dir.exists()

    source = Job(src, 2).run_dir
    source.mkdir(parents=True)
    for name, text in {"run.json": "{}", "checkpoint.pt": "weights", "log.csv": "frames\n512\n", "done.json": "{}",
                       "eval_GoToDoor.json": "{}"}.items():
        (source / name).write_text(text)
    job.copy_source()
    assert sorted(p.name for p in job.run_dir.iterdir()) == ["checkpoint.pt", "log.csv", "run.json"]
    assert not job.trained()
    argv = job.train_argv()
    assert argv[argv.index("--frames") + 1] == "8192" and argv[-2:] == ["--resume", "--curriculum-train-on"]
    (job.run_dir / "log.csv").write_text("frames\n512\n1024\n")
    job.copy_source()  # a rerun resumes the copy: it is not made again
    assert (job.run_dir / "log.csv").read_text() == "frames\n512\n1024\n"
