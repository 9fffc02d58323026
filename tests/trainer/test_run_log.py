"""run_log readers: the wall time of a run over its invocations."""

from __future__ import annotations

import pytest

from lgrl_trainer.runs.run_log import training_seconds


def _rows(*elapsed: float) -> list[dict[str, str]]:
    return [{"update": str(i + 1), "time/elapsed_s": str(e)} for i, e in enumerate(elapsed)]


@pytest.mark.parametrize(
    ("elapsed", "expected"),
    [
        ((), 0.0),
        ((2.0, 4.5, 7.0), 7.0),  # one invocation: its last elapsed
        ((2.0, 4.5, 1.5, 3.0), 7.5),  # killed after 4.5 s, resumed: 4.5 + 3.0
        ((3.0, 1.0, 2.0, 0.5, 6.0), 11.0),  # two resumes: 3 + 2 + 6
    ],
)
def test_training_seconds_adds_each_invocation(elapsed: tuple[float, ...], expected: float) -> None:
    assert training_seconds(_rows(*elapsed)) == pytest.approx(expected)


def test_resume_drops_a_half_written_last_row(tmp_path) -> None:
    from lgrl_trainer.runs.run_log import COLUMNS, RunLog, read_rows

    run = RunLog(tmp_path, tensorboard=False)
    for update in (1, 2):
        run.write({c: 0 for c in COLUMNS} | {"update": update, "frames": 256 * update, "charts/env": "E"}, 512)
    run.close()
    with open(tmp_path / "log.csv", "a") as f:
        f.write("3,768,0,E")  # killed while writing the row of update 3, after its checkpoint
    RunLog(tmp_path, tensorboard=False, resume_update=3).close()
    rows = read_rows(tmp_path / "log.csv")
    assert [r["update"] for r in rows] == ["1", "2"]
    assert (tmp_path / "log.csv").read_text().endswith("\n")


def test_a_new_log_has_the_extra_columns_and_a_resumed_one_keeps_its_own_header(tmp_path) -> None:
    from lgrl_trainer.runs.run_log import COLUMNS, RunLog, per_env_columns, read_rows

    extra = per_env_columns(["A", "B"])
    assert extra == ("env/A/episodes", "env/A/success_rate", "env/A/return", "env/A/episode_length",
                     "env/B/episodes", "env/B/success_rate", "env/B/return", "env/B/episode_length")
    row = {c: 0 for c in COLUMNS} | {"update": 1, "frames": 256, "charts/env": "A,B"} | {c: 0.5 for c in extra}
    new, old = tmp_path / "new", tmp_path / "old"
    for d in (new, old):
        d.mkdir()
    RunLog(new, tensorboard=False, extra_columns=extra).close()
    assert RunLog(new, tensorboard=False, extra_columns=extra).columns == (*COLUMNS, *extra)

    # A log begun by a trainer without per-env columns: resumed, it keeps its header and its
    # rows line up; the per-env values of the row are left out rather than shifting columns.
    log = RunLog(old, tensorboard=False)
    log.write(row, 512)
    log.close()
    resumed = RunLog(old, tensorboard=False, resume_update=1, extra_columns=extra)
    resumed.write(row | {"update": 2, "frames": 512}, 512)
    resumed.close()
    rows = read_rows(old / "log.csv")
    assert [(r["update"], r["frames"], r["charts/env"]) for r in rows] == [("1", "256", "A,B"), ("2", "512", "A,B")]
    assert set(rows[1]) == set(COLUMNS)
