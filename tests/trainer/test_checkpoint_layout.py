"""Checkpoints written before the trainer's modules moved into layers still load, evaluate and resume.

tests/trainer/data/flat-layout-run/ is a run made at commit 3e8d7e3, the last one with the flat
layout (lgrl_trainer/checkpoint.py, train.py, ...), by

    lgrl-trainer train --env MiniGrid-GoToObject-6x6-N2-v0 --method lgrl --frames 512 --num-envs 4 \
        --rollout-len 64 --no-concurrent --no-tensorboard --word-embedding 8 --text-hidden 16 \
        --image-embedding 16 --memory-hidden 16 --head-hidden 16 --seed 3 --run-dir tests/trainer/data/flat-layout-run

(log.csv left out). A checkpoint pickles plain data only (tensors, dicts, RNG states; TrainState is
saved as a dict), so no module path is stored in it and a move cannot break it; the guard below
keeps it so.
"""

from __future__ import annotations

import io
import json
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import torch

from lgrl_trainer.rl.config import TrainConfig
from lgrl_trainer.runs.checkpoint import CHECKPOINT_NAME, TrainState, check_vocab, load_checkpoint, save_checkpoint
from lgrl_trainer.runs.policy_agent import load_run_config
from lgrl_trainer.runs.train import build_model

FLAT_RUN = Path(__file__).parent / "data" / "flat-layout-run"
TRAINER = str(Path(sys.executable).parent / "lgrl-trainer")
ENV = "MiniGrid-GoToObject-6x6-N2-v0"
# `eval --checkpoint FLAT_RUN --env ENV --episodes 2` at commit 3e8d7e3 (seed 0, sampled actions).
FLAT_EVAL = {"episodes": 2, "success_rate": 0.0, "avg_steps": 2.5, "planner_calls_per_episode": 1.0}


def _pickle_bytes(path: Path) -> bytes:
    with zipfile.ZipFile(path) as z:
        return b"".join(z.read(n) for n in z.namelist() if n.endswith(".pkl"))


def test_a_flat_layout_checkpoint_loads_into_the_model() -> None:
    ckpt = load_checkpoint(FLAT_RUN)
    assert ckpt["state"] == TrainState(frames=512, update=2, episodes=146, stage=0, stage_start_frames=0, env_episodes={})
    check_vocab(ckpt, FLAT_RUN)
    cfg = load_run_config(FLAT_RUN)
    assert (cfg.method, cfg.model.memory_hidden) == ("lgrl", 16)
    build_model(cfg).load_state_dict(ckpt["model"])  # strict: every weight where the model wants it


def test_checkpoints_pickle_no_trainer_class(tmp_path: Path) -> None:
    """Neither the committed checkpoint nor a new one names a module of lgrl_trainer: the pickle
    would then need that module at its old path to load."""
    cfg = TrainConfig(num_envs=4, rollout_len=64)
    model = build_model(cfg)
    save_checkpoint(tmp_path, model, torch.optim.Adam(model.parameters()), TrainState(frames=3), {"run_id": "r"})
    for path in (FLAT_RUN / CHECKPOINT_NAME, tmp_path / CHECKPOINT_NAME):
        assert b"lgrl_trainer" not in _pickle_bytes(path), path


def test_eval_of_a_flat_layout_checkpoint_gives_the_flat_layout_figures(tmp_path: Path) -> None:
    out = tmp_path / "eval.json"
    result = subprocess.run([TRAINER, "--log-level", "WARNING", "eval", "--checkpoint", str(FLAT_RUN), "--env", ENV,
                             "--episodes", "2", "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    got = json.loads(out.read_text())
    assert {k: got[k] for k in FLAT_EVAL} == FLAT_EVAL


def test_a_flat_layout_run_resumes(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    shutil.copytree(FLAT_RUN, run_dir)
    result = subprocess.run([TRAINER, "--log-level", "WARNING", "train", "--resume", "--run-dir", str(run_dir),
                             "--frames", "768", "--no-tensorboard", "--no-progress"],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    state = load_checkpoint(run_dir)["state"]
    assert (state.update, state.frames) == (3, 768)
    assert io.StringIO((run_dir / "log.csv").read_text()).readline().startswith("update,frames")
