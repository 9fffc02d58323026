"""run_log readers: the wall time of a run over its invocations."""

from __future__ import annotations

import pytest

from lgrl_trainer.run_log import training_seconds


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
    from lgrl_trainer.run_log import COLUMNS, RunLog, read_rows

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
