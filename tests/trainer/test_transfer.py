"""The tuned KeyCorridor protocol (lgrl_trainer.tools.transfer): zero-shot guard, seed summaries,
the published agents' slim checkpoints."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from lgrl_trainer.tools import transfer
from lgrl_trainer.tools.evaluate import wilson_interval
from lgrl_trainer.tools.experiments.command import add_arguments
from lgrl_trainer.tools.experiments.settings import (
    KEYCORRIDOR_CURRICULUM,
    KEYCORRIDOR_STAGE_FRAMES,
    PAPER_TABLE2,
    settings_from_args,
)
from lgrl_trainer.tools.experiments.transfer import transfer_runs

TRAINER = [sys.executable, "-m", "lgrl_trainer.cli"]


def _runs(results: Path, protocol: str, methods: str) -> list:
    """The protocol's runs as `experiments transfer --protocol P --methods M` would train them."""
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["transfer", "--protocol", protocol, "--results-dir", str(results), "--methods", methods])
    return transfer_runs(settings_from_args(args, 0), transfer.PROTOCOLS[protocol])


def test_the_curriculum_plays_no_zero_shot_family() -> None:
    transfer.check_zero_shot()
    for stage in ("UnlockPickup", "GoToObj", "MiniGrid-BlockedUnlockPickup-v0"):
        with pytest.raises(ValueError, match="zero-shot"):
            transfer.check_zero_shot((*transfer.STAGES, stage))


def test_lgrl_seeds_train_first() -> None:
    names = [a.name for a in transfer.agents(["base", "lgrl", "no-guidance"])]
    assert names == ["lgrl-s1", "lgrl-s2", "lgrl-s3", "base-s1", "no-guidance-s1"]
    with pytest.raises(ValueError, match="unknown method"):
        transfer.agents(["lgrll"])


def test_the_paper_protocol_trains_one_seed_per_method_with_the_papers_settings(tmp_path: Path) -> None:
    paper = transfer.PAPER
    assert [a.name for a in transfer.agents(["base", "lgrl"], paper)] == ["lgrl-s1", "base-s1"]
    (run,) = _runs(tmp_path, "paper", "lgrl")
    assert run.run_dir == tmp_path / "agents" / "keycorridor-paper" / "lgrl-s1"
    argv = run.args
    # `experiments keycorridor`'s run: its stages, stage budget and text layout, the trainer's
    # defaults for the rest (no lr, fusion, entropy or rehearsal flag)
    assert argv[argv.index("--curriculum") + 1] == ",".join(KEYCORRIDOR_CURRICULUM)
    assert argv[argv.index("--curriculum-stage-frames") + 1] == str(KEYCORRIDOR_STAGE_FRAMES)
    assert argv[argv.index("--text-layout") + 1] == "joint"
    assert not {"--lr", "--text-fusion", "--entropy-coef-env", "--curriculum-rehearsal"} & set(argv)
    assert paper.frames == 10_000_000 and paper.planner_env == ()
    # its rows come first in a table beside ours, after the committed paper-protocol row
    (tmp_path / "paper").mkdir(), (tmp_path / "tuned").mkdir()
    _eval_json(tmp_path / "paper" / "lgrl-s1_GoToObj_rule.json", 0.7, 30.0)
    _eval_json(tmp_path / "tuned" / "lgrl-s1_GoToObj_rule.json", 0.9, 9.0)
    md = transfer.tuned_markdown(transfer.tuned_table(tmp_path / "paper", paper_rows=[], protocol=paper), PAPER_TABLE2,
                                 [transfer.tuned_table(tmp_path / "tuned", paper_rows=[])])
    assert md.index("| lgrl | ours (paper's hyperparameters) |") < md.index("published agents) | - | 0.700") < md.index("| lgrl | ours (tuned) |")


def test_seed_summary_is_exact() -> None:
    cells = [{"seed": 1, "success_rate": 0.9, "avg_steps": 70.0, "episodes": 1000},
             {"seed": 2, "success_rate": 1.0, "avg_steps": 60.0, "episodes": 1000}]
    s = transfer.summarize_seeds(cells)
    assert s["success_mean"] == pytest.approx(0.95) and (s["success_min"], s["success_max"]) == (0.9, 1.0)
    assert s["steps_mean"] == 65.0 and (s["steps_min"], s["steps_max"]) == (60.0, 70.0)
    lo, hi = wilson_interval(1900, 2000)
    assert s["pooled_ci95"] == [round(lo, 4), round(hi, 4)] and s["episodes"] == 2000


def _eval_json(path: Path, success: float, steps: float) -> None:
    path.write_text(json.dumps({"success_rate": success, "avg_steps": steps, "episodes": 1000, "ci95": [0, 1]}))


def test_table_meets_a_target_on_the_seed_mean_only(tmp_path: Path) -> None:
    for seed, (succ, steps) in enumerate([(1.0, 5.0), (0.99, 5.5), (0.99, 6.4)], start=1):
        _eval_json(tmp_path / f"lgrl-s{seed}_GoToObj_rule.json", succ, steps)
    _eval_json(tmp_path / "lgrl-s1_UnlockPickup_rule.json", 0.95, 36.0)
    table = transfer.tuned_table(tmp_path, paper_rows=[])
    met = {t["env"]: t["met"] for t in table["targets"]}
    # GoToObj: mean 0.9933 / 5.63 meets >= 0.99 / <= 6 though seed 3 alone misses the steps.
    assert met["GoToObj"] is True and met["UnlockPickup"] is False and met["KeyCorridorS3R3"] is None
    md = transfer.tuned_markdown(table, PAPER_TABLE2)
    assert "| lgrl | ours (tuned) | - | 0.993 / 5.63 (0.990-1.000" in md


def test_a_published_agent_evaluates_and_refuses_to_resume(tmp_path: Path) -> None:
    run_dir = tmp_path / "agent"
    train = subprocess.run([*TRAINER, "train", "--no-tensorboard", "--env", "GoToDoor", "--method", "lgrl", "--text-fusion", "film",
                            "--num-envs", "8", "--rollout-len", "64", "--frames", "512", "--no-concurrent", "--run-dir", str(run_dir)],
                           capture_output=True, timeout=300)
    assert train.returncode == 0, train.stderr.decode()[-2000:]
    before = (run_dir / "checkpoint.pt").stat().st_size
    assert transfer.slim_checkpoint(run_dir) and not transfer.slim_checkpoint(run_dir)
    assert (run_dir / "checkpoint.pt").stat().st_size < before / 2
    assert "optimizer" not in torch.load(run_dir / "checkpoint.pt", weights_only=False)
    ev = subprocess.run([*TRAINER, "eval", "--checkpoint", str(run_dir), "--env", "GoToDoor", "--episodes", "4", "--batch", "2"],
                        capture_output=True, timeout=300)
    assert ev.returncode == 0, ev.stderr.decode()[-2000:]
    again = subprocess.run([*TRAINER, "train", "--resume", "--frames", "1024", "--run-dir", str(run_dir)],
                           capture_output=True, timeout=300)
    assert again.returncode == 2
    err = again.stderr.decode()
    assert "published agent" in err and "Traceback" not in err


def test_protocols_differ_only_in_what_the_doors_protocol_adds() -> None:
    from lgrl_trainer.tools.experiments.transfer import PROTOCOL_NAMES

    assert PROTOCOL_NAMES == tuple(transfer.PROTOCOLS)
    tuned, fine = transfer.TUNED, transfer.FINE
    assert fine.train_args[: len(tuned.train_args)] == tuned.train_args
    assert fine.train_args[len(tuned.train_args):] == (
        "--curriculum-rehearsal-weighting", "deficit", "--curriculum-rehearsal-after", "0.5", "--door-subgoals", "all",
        "--approach-subgoals", "--curriculum-final-threshold", "0.99")
    # The planner service of its runs and evaluations plans as its trainer does.
    assert dict(fine.planner_env) == {"LGRL_PLANNER_RULE_DOOR_SUBGOALS": "all", "LGRL_PLANNER_RULE_APPROACH_SUBGOALS": "true"}
    assert tuned.planner_env == ()
    assert len({p.experiment for p in transfer.PROTOCOLS.values()}) == len(transfer.PROTOCOLS)


def test_a_later_protocols_table_shows_the_earlier_rows_beside_its_own(tmp_path: Path) -> None:
    tuned_dir, fine_dir = tmp_path / "tuned", tmp_path / "fine"
    tuned_dir.mkdir(), fine_dir.mkdir()
    _eval_json(tuned_dir / "lgrl-s1_KeyCorridorS3R3_rule.json", 0.9, 80.0)
    _eval_json(fine_dir / "lgrl-s1_KeyCorridorS3R3_rule.json", 0.99, 60.0)
    tuned = transfer.tuned_table(tuned_dir, paper_rows=[])
    fine = transfer.tuned_table(fine_dir, paper_rows=[], protocol=transfer.FINE)
    assert fine["planner_env"]["LGRL_PLANNER_RULE_DOOR_SUBGOALS"] == "all"
    md = transfer.tuned_markdown(fine, PAPER_TABLE2, [tuned])
    assert "| lgrl | ours (tuned) | 0.900 / 80.00 |" in md
    assert "| lgrl | ours (tuned, finer subgoals) | 0.990 / 60.00 |" in md
    assert md.index("ours (tuned) | 0.900") < md.index("finer subgoals) | 0.990")
    assert "planner `LGRL_PLANNER_RULE_DOOR_SUBGOALS=all LGRL_PLANNER_RULE_APPROACH_SUBGOALS=true`" in md


def test_the_mixed_protocol_trains_each_larger_agent_on_with_every_stage_at_once(tmp_path: Path) -> None:
    mixed = transfer.MIXED
    assert mixed.init_from == transfer.LARGER.experiment and mixed.stages == transfer.LARGER.stages
    assert mixed.planner_env == transfer.LARGER.planner_env
    runs = _runs(tmp_path, "mixed", "lgrl,base")
    assert [r.run_dir for r in runs] == [tmp_path / "agents" / "keycorridor-mixed" / n for n in ("lgrl-s1", "lgrl-s2", "lgrl-s3", "base-s1")]
    argv = runs[3].args
    assert argv[argv.index("--init-from") + 1] == str(tmp_path / "agents" / "keycorridor-larger" / "base-s1")
    assert argv[argv.index("--env") + 1] == ",".join(transfer.LARGER.stages) and "--curriculum" not in argv
    # the larger agents' architecture (train --init-from refuses another)
    for flag, value in (("--text-fusion", "film"), ("--text-layout", "split")):
        assert argv[argv.index(flag) + 1] == value
    md = transfer.tuned_markdown(transfer.tuned_table(tmp_path, paper_rows=[], protocol=mixed), PAPER_TABLE2)
    assert "the `keycorridor-larger` agents trained on with GoToDoor, GoToObject," in md


def test_the_s3r3_weighted_protocol_weights_s3r3_slots_and_its_table_says_so(tmp_path: Path) -> None:
    weighted = transfer.S3R3_WEIGHTED
    assert weighted.init_from == transfer.MIXED_GOTO8X8_REC16_3M.experiment
    argv = _runs(tmp_path, "s3r3-weighted", "lgrl")[0].args
    stages = argv[argv.index("--env") + 1].split(",")
    weights = argv[argv.index("--env-weights") + 1].split(",")
    assert dict(zip(stages, weights)) == {s: "3" if s == "KeyCorridorS3R3" else "1" for s in weighted.stages}
    assert argv[argv.index("--recurrence") + 1] == "16"
    md = transfer.tuned_markdown(transfer.tuned_table(tmp_path, paper_rows=[], protocol=weighted), PAPER_TABLE2)
    assert "played at once (slots weighted 1,1,1,1,3,1,1,1)" in md and "even slots" not in md
    mixed = transfer.tuned_markdown(transfer.tuned_table(tmp_path, paper_rows=[], protocol=transfer.MIXED), PAPER_TABLE2)
    assert "played at once (even slots)" in mixed
    longer = _runs(tmp_path, "s3r3-weighted-2m", "base")[0].args
    assert longer[longer.index("--init-from") + 1] == str(tmp_path / "agents" / "keycorridor-s3r3-weighted" / "base-s1")
    assert longer[longer.index("--env-weights") + 1] == transfer.S3R3_WEIGHTS


def test_an_evaluation_that_records_no_batch_is_named_not_re_made(tmp_path: Path) -> None:
    path = tmp_path / "agent_GoToObj_rule.json"
    path.write_text(json.dumps({"checkpoint": "x", "env": "BabyAI-GoToObj-v0", "episodes": 5, "seed": 0,
                                "backend": "rule", "success_rate": 1.0, "avg_steps": 6.0}))
    problems = transfer.check_published([path], ["false"], "http://127.0.0.1:1", jobs=1)
    assert problems == [f"{path.name}: records no batch, so it cannot be re-made"]
