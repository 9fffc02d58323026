"""`make table`'s check (transfer.check_published): a real agent, evaluated through a real planner
service with rule and noisy-rule subgoals in batches, is re-made exactly, two evaluations at a time;
a committed figure that differs is named."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from lgrl_trainer.tools import transfer
from planner_server import running_planner  # tests/e2e helper

TRAINER = [sys.executable, "-m", "lgrl_trainer.cli"]
ENV = "MiniGrid-GoToObject-6x6-N2-v0"  # ends on the first toggle or done: every sampled action shows


def _publish(run_dir: Path, eval_dir: Path, url: str, backend: str) -> Path:
    out = eval_dir / f".raw-{backend}.json"
    ev = subprocess.run([*TRAINER, "eval", "--checkpoint", str(run_dir), "--env", ENV, "--episodes", "24", "--seed", "0",
                         "--planner-url", url, "--backend", backend, "--batch", "6", "--json", str(out)],
                        capture_output=True, timeout=300)
    assert ev.returncode == 0, ev.stderr.decode()[-2000:]
    result = json.loads(out.read_text())  # one env: the summary itself
    out.unlink()
    path = eval_dir / f"agent_GoToObject_{backend}.json"
    path.write_text(json.dumps({**result, "batch": 6, "checkpoint": str(run_dir)}))
    return path


def test_published_evaluations_are_re_made_exactly_and_a_changed_one_is_named(tmp_path: Path) -> None:
    run_dir, eval_dir = tmp_path / "agent", tmp_path / "eval"
    eval_dir.mkdir()
    train = subprocess.run([*TRAINER, "train", "--no-tensorboard", "--env", ENV, "--method", "lgrl", "--num-envs", "8",
                            "--rollout-len", "64", "--frames", "1024", "--no-concurrent", "--run-dir", str(run_dir)],
                           capture_output=True, timeout=300)
    assert train.returncode == 0, train.stderr.decode()[-2000:]
    with running_planner(tmp_path) as planner:
        rule = _publish(run_dir, eval_dir, planner.url, "rule")
        noisy = _publish(run_dir, eval_dir, planner.url, "noisy-rule")
        assert transfer.check_published(sorted(eval_dir.glob("*.json")), TRAINER, planner.url, jobs=2) == []
        changed = json.loads(noisy.read_text())
        changed["avg_steps"] += 1.0
        noisy.write_text(json.dumps(changed))
        problems = transfer.check_published(sorted(eval_dir.glob("*.json")), TRAINER, planner.url, jobs=2)
    assert len(problems) == 1 and problems[0].startswith(f"{noisy.name}: avg_steps") and rule.name not in problems[0]
    assert not list(eval_dir.glob(".check-*"))  # the re-made files are cleaned up
