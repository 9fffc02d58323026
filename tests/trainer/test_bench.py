"""`lgrl-trainer bench` end to end on a tiny size: it starts the planner service, runs the real
training loop for base and lgrl, and writes the JSON with every figure (no timing assertions:
the machine is shared)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

KEYS = (
    "raw_env_fps", "raw_env_fps_fast_obs", "raw_env_fps_workers", "rollout_fps_base", "rollout_fps_lgrl",
    "train_fps_base", "train_fps_lgrl", "lgrl_over_base", "train_over_raw", "planner_requests_per_vector_step",
    "planner_items_per_vector_step", "peak_rss_mib", "peak_rss_learner_mib", "peak_rss_collector_mib",
)


def test_bench_writes_every_figure(tmp_path: Path) -> None:
    out = tmp_path / "bench" / "unlock.json"
    cmd = [sys.executable, "-m", "lgrl_trainer.cli", "--log-level", "WARNING", "bench", "--env", "UnlockPickup",
           "--json", str(out), "--frames", "256", "--warmup-updates", "1", "--num-envs", "8", "--rollout-len", "32",
           "--raw-steps", "300", "--rollouts", "1"]
    proc = subprocess.run(cmd, capture_output=True, timeout=300)
    assert proc.returncode == 0, proc.stderr.decode()[-3000:]
    result = json.loads(out.read_text())
    for key in KEYS:
        assert isinstance(result[key], float) and result[key] >= 0, key
    for key in ("raw_env_fps", "train_fps_base", "train_fps_lgrl", "peak_rss_learner_mib", "peak_rss_collector_mib"):
        assert result[key] > 0, key
    assert result["lgrl_over_base"] == result["train_fps_lgrl"] / result["train_fps_base"]
    assert result["train_over_raw"] == result["train_fps_base"] / result["raw_env_fps"]
    assert result["planner_requests_per_vector_step"] <= 1.0 + 1e-9
    assert result["settings"]["env"] == "MiniGrid-UnlockPickup-v0"
    assert result["settings"]["frames_per_update"] == 256
    # two runs per method (ABBA), one measured update each
    assert [r["updates"] for r in result["runs"]["base"]] == [1, 1] and result["lgrl"]["updates"] == 2
    assert result["components"]["collect_s"] > 0 and result["components"]["update_s"] > 0
    assert result["machine"]["cpu_count"] >= 1 and result["machine"]["torch_threads"] == 1
    assert b"train fps base" in proc.stdout


def test_bench_measures_lgrl_with_the_planner_far_away(tmp_path: Path) -> None:
    out = tmp_path / "latency.json"
    cmd = [sys.executable, "-m", "lgrl_trainer.cli", "--log-level", "WARNING", "bench", "--env", "UnlockPickup",
           "--json", str(out), "--frames", "256", "--warmup-updates", "1", "--num-envs", "8", "--rollout-len", "32",
           "--planner-latency-ms", "0,50,300", "--latency-only", "--repeats", "1"]
    proc = subprocess.run(cmd, capture_output=True, timeout=600)
    assert proc.returncode == 0, proc.stderr.decode()[-3000:]
    result = json.loads(out.read_text())
    fps, ratio = result["lgrl_fps_at_latency"], result["lgrl_over_loopback_at_latency"]
    assert set(fps) == set(ratio) == {"0", "50", "300"} and all(v > 0 for v in fps.values())
    assert ratio["0"] == 1.0 and ratio["300"] == fps["300"] / fps["0"]
    # one run per latency here (--repeats 1), one measured update each
    assert all([r["updates"] for r in runs] == [1] for runs in result["latency_runs"].values())
    assert all(result["latency"][lat]["planner_calls_per_vector_step"] <= 1.0 + 1e-9 for lat in fps)
    assert "train_fps_base" not in result and b"of loopback" in proc.stdout
