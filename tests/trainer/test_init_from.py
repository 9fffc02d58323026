"""--init-from: a new run that starts from another run's weights, with a fresh optimizer and
counters; a mismatched architecture or a directory with nothing to load is refused up front."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import torch

from lgrl_trainer.rl.config import TrainConfig
from lgrl_trainer.rl.ppo import PPO
from lgrl_trainer.runs.checkpoint import TrainState, load_checkpoint, save_checkpoint, write_run_file
from lgrl_trainer.runs.train import Trainer, build_model

torch.set_num_threads(1)

TRAIN = [sys.executable, "-m", "lgrl_trainer.cli", "train", "--num-envs", "4", "--rollout-len", "64",
         "--save-every", "1", "--no-tensorboard", "--seed", "3", "--env", "GoToDoor"]


def _source_run(run_dir: Path, cfg: TrainConfig, seed: int) -> dict[str, torch.Tensor]:
    """A run directory as training leaves it: run.json and a checkpoint of random weights."""
    torch.manual_seed(seed)
    model = build_model(cfg)
    write_run_file(run_dir, "run-source", cfg.to_dict())
    save_checkpoint(run_dir, model, PPO(model, cfg.ppo).optimizer, TrainState(frames=4096, update=16, stage=1))
    return {k: v.clone() for k, v in model.state_dict().items()}


def _equal(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_a_new_run_starts_from_the_source_weights_with_fresh_counters(tmp_path: Path) -> None:
    source = _source_run(tmp_path / "source", TrainConfig(), seed=7)
    (tmp_path / "new").mkdir()
    cfg = TrainConfig(run_dir=str(tmp_path / "new"), init_from=str(tmp_path / "source"))
    trainer = Trainer(cfg, "run-new", resume=False, tensorboard=False)
    assert _equal(trainer.model.state_dict(), source)
    assert trainer.state == TrainState()  # its own frames, updates and stage, from zero
    assert not trainer.ppo.optimizer.state_dict()["state"]  # no Adam moments carried over
    trainer.runlog.close()


def test_resuming_an_init_from_run_loads_its_own_checkpoint(tmp_path: Path) -> None:
    _source_run(tmp_path / "source", TrainConfig(), seed=7)
    cfg = TrainConfig(run_dir=str(tmp_path / "new"), init_from=str(tmp_path / "source"))
    own = _source_run(tmp_path / "new", cfg, seed=8)  # the new run's own later checkpoint
    trainer = Trainer(cfg, "run-new", resume=True, tensorboard=False)
    assert _equal(trainer.model.state_dict(), own) and trainer.state.update == 16
    trainer.runlog.close()


def test_cli_trains_from_a_source_and_records_it(tmp_path: Path) -> None:
    source = _source_run(tmp_path / "source", TrainConfig(), seed=7)
    out = subprocess.run(TRAIN + ["--frames", "256", "--run-dir", str(tmp_path / "new"),
                                  "--init-from", str(tmp_path / "source")], capture_output=True, timeout=240)
    assert out.returncode == 0, out.stderr.decode()[-2000:]
    assert b"starts from the weights of" in out.stderr
    from lgrl_trainer.runs.checkpoint import read_run_file

    assert read_run_file(tmp_path / "new")["settings"]["init_from"] == str(tmp_path / "source")
    trained = load_checkpoint(tmp_path / "new")
    assert trained["state"].frames == 256  # its own count, not the source's 4096
    assert not _equal(trained["model"], source)  # one PPO update moved the weights


def test_cli_refuses_a_source_of_another_architecture(tmp_path: Path) -> None:
    _source_run(tmp_path / "source", TrainConfig(model=replace(TrainConfig().model, text_fusion="film")), seed=7)
    out = subprocess.run(TRAIN + ["--frames", "256", "--run-dir", str(tmp_path / "new"),
                                  "--init-from", str(tmp_path / "source")], capture_output=True, timeout=120)
    assert out.returncode == 2
    assert b"text_fusion=film" in out.stderr and b"text_fusion=concat" in out.stderr
    assert not (tmp_path / "new").exists()  # refused before anything was written


def test_cli_refuses_a_source_with_nothing_to_load(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    out = subprocess.run(TRAIN + ["--frames", "256", "--run-dir", str(tmp_path / "new"),
                                  "--init-from", str(tmp_path / "empty")], capture_output=True, timeout=120)
    assert out.returncode == 2 and b"not a run directory" in out.stderr
    write_run_file(tmp_path / "empty", "run-empty", TrainConfig().to_dict())
    out = subprocess.run(TRAIN + ["--frames", "256", "--run-dir", str(tmp_path / "new2"),
                                  "--init-from", str(tmp_path / "empty")], capture_output=True, timeout=120)
    assert out.returncode == 2 and b"has no checkpoint.pt" in out.stderr
