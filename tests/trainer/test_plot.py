"""`lgrl-trainer plot`: seeds' curves smoothed, interpolated onto one frames grid, averaged; PNG + CSV."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from lgrl_trainer.cli import main
from lgrl_trainer.runs.run_log import COLUMNS, per_env_columns
from lgrl_trainer.tools.plot import Curve, PlotError, aggregate, metric_label, parse_run_spec, read_curve, smooth


def write_log(run_dir: Path, frames: list[int], returns: list[float], success: list[float] | None = None,
              episodes: list[int] | None = None) -> Path:
    """A log.csv with the trainer's columns (unlisted ones 0)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    success = success if success is not None else [r / 2 for r in returns]
    with open(run_dir / "log.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS, restval=0)
        writer.writeheader()
        for i, (fr, r, s) in enumerate(zip(frames, returns, success), start=1):
            writer.writerow({"update": i, "frames": fr, "charts/env": "MiniGrid-UnlockPickup-v0,MiniGrid-GoToObject-6x6-N2-v0",
                             "charts/return": r, "charts/success_rate": s,
                             "charts/episodes": episodes[i - 1] if episodes else 10 * i})
    return run_dir


def test_aggregate_interpolates_seeds_onto_the_shared_frames_range() -> None:
    a = Curve("a", np.array([0.0, 10.0, 20.0]), np.array([0.0, 1.0, 2.0]))
    b = Curve("b", np.array([5.0, 15.0, 25.0]), np.array([1.0, 1.0, 1.0]))
    agg = aggregate("lgrl", [a, b], points=4)
    # shared range: latest start 5, earliest end 20; a interpolates to 0.5, 1, 1.5, 2
    np.testing.assert_allclose(agg.frames, [5, 10, 15, 20])
    np.testing.assert_allclose(agg.mean, [0.75, 1.0, 1.25, 1.5])
    np.testing.assert_allclose(agg.low, [0.5, 1.0, 1.0, 1.0])
    np.testing.assert_allclose(agg.high, [1.0, 1.0, 1.5, 2.0])
    np.testing.assert_allclose(agg.std, [0.25, 0.0, 0.25, 0.5])
    assert agg.seeds == 2
    np.testing.assert_allclose(agg.band("std")[0], [0.5, 1.0, 1.0, 1.0])


def test_aggregate_rejects_runs_without_a_common_range() -> None:
    a = Curve("a", np.array([0.0, 10.0]), np.array([0.0, 1.0]))
    b = Curve("b", np.array([20.0, 30.0]), np.array([0.0, 1.0]))
    with pytest.raises(PlotError, match="share no frames range"):
        aggregate("x", [a, b])


@pytest.mark.parametrize(
    ("window", "expected"),
    [(1, [1.0, 2.0, 3.0, 4.0]), (2, [1.0, 1.5, 2.5, 3.5]), (3, [1.0, 1.5, 2.0, 3.0]), (10, [1.0, 1.5, 2.0, 2.5])],
)
def test_smooth_is_a_trailing_mean(window: int, expected: list[float]) -> None:
    np.testing.assert_allclose(smooth(np.array([1.0, 2.0, 3.0, 4.0]), window), expected)


def test_read_curve_sorts_and_keeps_the_last_row_of_repeated_frames(tmp_path: Path) -> None:
    run = write_log(tmp_path / "r", [256, 512, 512, 768], [0.1, 0.2, 0.3, 0.4])
    curve = read_curve(run, "charts/return")
    np.testing.assert_allclose(curve.frames, [256, 512, 768])
    np.testing.assert_allclose(curve.values, [0.1, 0.3, 0.4])
    # a CSV path works as well as a run directory
    np.testing.assert_allclose(read_curve(run / "log.csv", "charts/success_rate").values, [0.05, 0.15, 0.2])


def test_read_curve_leaves_out_a_half_written_last_row(tmp_path: Path) -> None:
    run = write_log(tmp_path / "r", [256, 512], [0.1, 0.2])
    with (run / "log.csv").open("a") as f:
        f.write("3,768,0")  # a run still training, caught mid-row
    np.testing.assert_allclose(read_curve(run, "charts/return").frames, [256, 512])


def test_read_curve_can_wait_for_a_full_window(tmp_path: Path) -> None:
    run = write_log(tmp_path / "r", [256, 512, 768], [1.0, 0.2, 0.3], episodes=[1, 199, 200])
    curve = read_curve(run, "charts/return", min_episodes=200)
    np.testing.assert_allclose(curve.frames, [768])
    np.testing.assert_allclose(read_curve(run, "charts/return", min_episodes=0).values, [1.0, 0.2, 0.3])
    with pytest.raises(PlotError, match="no rows yet with 201 episodes ended"):
        read_curve(run, "charts/return", min_episodes=201)


def test_a_per_env_curve_waits_for_that_envs_window(tmp_path: Path) -> None:
    env = "MiniGrid-UnlockPickup-v0"
    path = tmp_path / "log.csv"
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=[*COLUMNS, *per_env_columns([env])], restval=0)
        writer.writeheader()
        for i, (all_eps, env_eps, s) in enumerate([(150, 50, 0.1), (300, 199, 0.2), (450, 200, 0.3)], start=1):
            writer.writerow({"update": i, "frames": 256 * i, "charts/episodes": all_eps,
                             f"env/{env}/episodes": env_eps, f"env/{env}/success_rate": s})
    curve = read_curve(path, f"env/{env}/success_rate", min_episodes=200)
    np.testing.assert_allclose(curve.frames, [768])
    np.testing.assert_allclose(curve.values, [0.3])
    assert metric_label(f"env/{env}/success_rate") == f"success rate, {env}"
    assert metric_label("charts/return") == "average return"


def test_parse_run_spec() -> None:
    assert parse_run_spec("lgrl=a,b") == ("lgrl", [Path("a"), Path("b")])
    for bad in ("lgrl", "=a", "lgrl="):
        with pytest.raises(PlotError, match="NAME=DIR"):
            parse_run_spec(bad)


def _read_rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize(("metric", "band"), [("charts/return", "minmax"), ("charts/success_rate", "std")])
def test_plot_command_writes_png_and_the_aggregated_csv(tmp_path: Path, metric: str, band: str) -> None:
    s1 = write_log(tmp_path / "lgrl" / "seed1", [0, 100, 200], [0.0, 0.4, 0.8])
    s2 = write_log(tmp_path / "lgrl" / "seed2", [0, 100, 200], [0.2, 0.6, 1.0])
    b1 = write_log(tmp_path / "base" / "seed1", [0, 50, 100, 150], [0.0, 0.1, 0.2, 0.3])
    out = tmp_path / "fig" / "return.png"
    rc = main(["plot", "--runs", f"lgrl={s1},{s2}", "--runs", f"base={b1}", "--metric", metric, "--band", band,
               "--points", "3", "--out", str(out), "--title", "UnlockPickup"])
    assert rc == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 5000
    rows = _read_rows(out.with_suffix(".csv"))
    assert [r["method"] for r in rows] == ["lgrl"] * 3 + ["base"] * 3
    lgrl = [r for r in rows if r["method"] == "lgrl"]
    scale = 1.0 if metric == "charts/return" else 0.5  # write_log's success is return / 2
    assert [int(r["frames"]) for r in lgrl] == [0, 100, 200]
    np.testing.assert_allclose([float(r["mean"]) for r in lgrl], np.array([0.1, 0.5, 0.9]) * scale)
    np.testing.assert_allclose([float(r["min"]) for r in lgrl], np.array([0.0, 0.4, 0.8]) * scale)
    np.testing.assert_allclose([float(r["std"]) for r in lgrl], np.array([0.1, 0.1, 0.1]) * scale)
    assert {r["seeds"] for r in lgrl} == {"2"}
    base = [r for r in rows if r["method"] == "base"]
    assert [int(r["frames"]) for r in base] == [0, 75, 150]
    np.testing.assert_allclose([float(r["mean"]) for r in base], np.array([0.0, 0.15, 0.3]) * scale)


def test_plot_command_smooths_before_averaging(tmp_path: Path) -> None:
    run = write_log(tmp_path / "r", [0, 10, 20, 30], [0.0, 1.0, 0.0, 1.0])
    out = tmp_path / "s.png"
    assert main(["plot", "--runs", f"m={run}", "--smooth", "2", "--points", "4", "--out", str(out)]) == 0
    np.testing.assert_allclose([float(r["mean"]) for r in _read_rows(tmp_path / "s.csv")], [0.0, 0.5, 0.5, 0.5])


def test_plot_command_says_what_is_missing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = write_log(tmp_path / "r", [0, 10], [0.0, 1.0])
    assert main(["plot", "--runs", f"m={run}", "--metric", "charts/nope", "--out", str(tmp_path / "x.png")]) == 2
    assert "charts/nope" in capsys.readouterr().err
    assert main(["plot", "--runs", f"m={tmp_path / 'absent'}", "--out", str(tmp_path / "x.png")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()
