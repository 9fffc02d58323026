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
