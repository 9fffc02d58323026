"""Checkpoints: atomic writes, and runs stopped by SIGTERM or SIGKILL that resume from their last
checkpoint with frames, update count, curriculum stage and weights restored."""

from __future__ import annotations

import csv
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from lgrl_trainer.rl.config import TrainConfig
from lgrl_trainer.rl.ppo import PPO
from lgrl_trainer.runs.checkpoint import CHECKPOINT_NAME, TrainState, load_checkpoint, save_checkpoint
from lgrl_trainer.runs.train import Trainer, build_model

torch.set_num_threads(1)

TRAIN = [sys.executable, "-m", "lgrl_trainer.cli", "train", "--num-envs", "4", "--rollout-len", "64",
         "--save-every", "1", "--no-tensorboard", "--seed", "3"]


def _rows(run_dir: Path) -> list[dict]:
    with open(run_dir / "log.csv") as f:
        return list(csv.DictReader(f))


def _wait_for(cond, timeout: float, proc: subprocess.Popen) -> None:
    end = time.monotonic() + timeout
    while not cond():
        if proc.poll() is not None:
            raise AssertionError(f"trainer exited early with {proc.returncode}: {proc.stderr.read().decode()[-2000:]}")
        if time.monotonic() > end:
            proc.kill()
            raise AssertionError("timed out waiting for the trainer")
        time.sleep(0.2)


def test_save_is_atomic_and_round_trips(tmp_path: Path) -> None:
    cfg = TrainConfig()
    model = build_model(cfg)
    ppo = PPO(model, cfg.ppo)
    save_checkpoint(tmp_path, model, ppo.optimizer, TrainState(frames=10, update=2, episodes=3, stage=1))
    assert [p.name for p in tmp_path.iterdir()] == [CHECKPOINT_NAME]  # no temporary file left
    ckpt = load_checkpoint(tmp_path)
    assert ckpt["state"] == TrainState(frames=10, update=2, episodes=3, stage=1)
    for k, v in model.state_dict().items():
        assert torch.equal(ckpt["model"][k], v)


def test_per_env_episode_counts_round_trip_and_old_checkpoints_load_without_them(tmp_path: Path) -> None:
    cfg = TrainConfig()
    model = build_model(cfg)
    state = TrainState(frames=512, update=2, episodes=9, env_episodes={"MiniGrid-UnlockPickup-v0": 2, "MiniGrid-GoToObject-6x6-N2-v0": 7})
    save_checkpoint(tmp_path, model, PPO(model, cfg.ppo).optimizer, state)
    assert load_checkpoint(tmp_path)["state"] == state
    # a checkpoint written before the field: its state dict has no such key
    payload = torch.load(tmp_path / CHECKPOINT_NAME, weights_only=False)
    del payload["state"]["env_episodes"]
    torch.save(payload, tmp_path / CHECKPOINT_NAME)
    assert load_checkpoint(tmp_path)["state"] == TrainState(frames=512, update=2, episodes=9)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_stopped_run_resumes_from_its_last_checkpoint(tmp_path: Path, sig: signal.Signals) -> None:
    run_dir = tmp_path / "run"
    args = ["--curriculum", "GoToDoor,GoToObject", "--frames", "200000", "--run-dir", str(run_dir)]
    proc = subprocess.Popen(TRAIN + args, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL)
    ckpt_path = run_dir / CHECKPOINT_NAME
    _wait_for(lambda: ckpt_path.exists() and (run_dir / "log.csv").exists() and len(_rows(run_dir)) >= 2, 240, proc)
    proc.send_signal(sig)
    rc = proc.wait(timeout=120)
    assert rc == (128 + signal.SIGTERM if sig == signal.SIGTERM else -signal.SIGKILL)
    saved = load_checkpoint(run_dir)
    state = saved["state"]
    assert state.update >= 1 and state.frames == 256 * state.update
    if sig == signal.SIGTERM:  # the handler saved after the update it was in
        assert state.update == int(_rows(run_dir)[-1]["update"])

    # The resumed trainer starts from exactly the saved weights, counters and stage.
    from lgrl_trainer.runs.checkpoint import read_run_file
    from lgrl_trainer.runs.train_args import config_from_dict

    info = read_run_file(run_dir)
    trainer = Trainer(config_from_dict(info["settings"]), info["run_id"], resume=True, tensorboard=False)
    assert trainer.state == state and trainer.curriculum.stage == state.stage
    for k, v in trainer.model.state_dict().items():
        assert torch.equal(saved["model"][k], v)
    trainer.runlog.close()

    target = state.frames + 2 * 256
    done = subprocess.run(TRAIN + args[:-4] + ["--frames", str(target), "--run-dir", str(run_dir), "--resume"],
                          capture_output=True, timeout=240)
    assert done.returncode == 0, done.stderr.decode()[-2000:]
    rows = _rows(run_dir)
    resumed = [r for r in rows if int(r["update"]) > state.update]
    assert [int(r["update"]) for r in resumed] == [state.update + 1, state.update + 2]
    assert int(resumed[-1]["frames"]) == target
    assert load_checkpoint(run_dir)["state"].update == state.update + 2
    assert read_run_file(run_dir)["run_id"] == info["run_id"]


def test_resume_restores_the_curriculum_stage(tmp_path: Path) -> None:
    cfg = TrainConfig(curriculum=["GoToDoor", "GoToObject", "KeyCorridorS3R1"], run_dir=str(tmp_path),
                      curriculum_stage_frames=4096)
    model = build_model(cfg)
    state = TrainState(frames=2048, update=2, stage=1, stage_start_frames=1024)
    save_checkpoint(tmp_path, model, PPO(model, cfg.ppo).optimizer, state)
    trainer = Trainer(cfg, "run-x", resume=True, tensorboard=False)
    assert trainer.curriculum.stage == 1 and trainer.slot_env_ids()[0] == "MiniGrid-GoToObject-6x6-N2-v0"
    assert trainer.curriculum.stage_start_frames == 1024 and trainer.curriculum.stage_frames == 4096
    trainer.runlog.close()


def test_resume_goes_on_with_the_windows_and_the_rehearsal_of_the_checkpoint(tmp_path: Path) -> None:
    # Without them a resumed run would start every rolling window empty: rehearsal that had
    # opened on the stage (--curriculum-rehearsal-after) would close until the stage paid again,
    # the deficit weighting would read every left stage as never passed, and the per-env log
    # would read 0.0 for stages it no longer plays.
    from lgrl_trainer.rl.vec_env import Episode

    cfg = TrainConfig(curriculum=["GoToDoor", "GoToObject", "KeyCorridorS3R1"], run_dir=str(tmp_path), curriculum_window=4,
                      curriculum_rehearsal=0.25, curriculum_rehearsal_after=0.5)
    door, obj = "MiniGrid-GoToDoor-5x5-v0", "MiniGrid-GoToObject-6x6-N2-v0"
    model = build_model(cfg)
    save_checkpoint(tmp_path, model, PPO(model, cfg.ppo).optimizer, TrainState(frames=2048, update=2, stage=1))
    first = Trainer(cfg, "run-x", resume=True, tensorboard=False)
    assert first._per_env_row()[f"env/{door}/success_rate"] is None  # an empty window is blank, not 0.0
    played = [Episode(door, 0.9, 5, True, 1), Episode(obj, 0.0, 64, False, 2), Episode(obj, 0.8, 9, True, 1),
              Episode(door, 0.7, 12, True, 1), Episode(door, 0.0, 30, False, 1), Episode(door, 0.9, 4, True, 1),
              Episode(door, 0.9, 4, True, 1)]
    for e in played:
        first.recent.append(e)
        first.recent_by_env[e.env_id].append(e)
    first.curriculum.record(played)
    first._rehearsal_open_stage = 1
    first.save()
    first.runlog.close()

    again = Trainer(cfg, "run-x", resume=True, tensorboard=False)
    assert list(again.recent) == played[-4:]
    assert list(again.recent_by_env[door]) == [e for e in played if e.env_id == door][-4:]
    assert list(again.recent_by_env[obj]) == [e for e in played if e.env_id == obj]
    assert again.curriculum.results == [False, True] and again.curriculum.success_rate == 0.5
    assert again._rehearsal_open() and again._rehearsal_open_stage == 1
    row = again._per_env_row()
    assert row[f"env/{door}/success_rate"] == 0.75 and row[f"env/{obj}/episode_length"] == pytest.approx(36.5)
    again.runlog.close()


def test_new_run_refuses_a_used_run_dir(tmp_path: Path) -> None:
    (tmp_path / "run.json").write_text("{}")
    out = subprocess.run(TRAIN + ["--frames", "256", "--run-dir", str(tmp_path)], capture_output=True, timeout=120)
    assert out.returncode == 2 and b"--resume" in out.stderr




def test_run_from_before_text_layouts_loads_as_joint(tmp_path: Path) -> None:
    # run.json files written before `text_layout` existed hold no such field; their weights are
    # the joint layout's (one GRU state), and resume and eval must rebuild exactly that model.
    from dataclasses import asdict

    from lgrl_trainer.rl.config import ModelConfig
    from lgrl_trainer.runs.train_args import config_from_dict

    old = TrainConfig(model=ModelConfig(text_layout="joint"), run_dir=str(tmp_path))
    model = build_model(old)
    save_checkpoint(tmp_path, model, PPO(model, old.ppo).optimizer, TrainState(frames=256, update=1))
    settings = asdict(old)
    del settings["model"]["text_layout"]
    cfg = config_from_dict(settings)
    assert cfg.model.text_layout == "joint" and TrainConfig().model.text_layout == "split"
    rebuilt = build_model(cfg)
    rebuilt.load_state_dict(load_checkpoint(tmp_path)["model"])
    assert rebuilt.text_dim == 128
    with pytest.raises(RuntimeError, match="size mismatch"):
        build_model(TrainConfig()).load_state_dict(load_checkpoint(tmp_path)["model"])


@pytest.mark.parametrize("bad", [["--curriculum-threshold", "2"], ["--curriculum-window", "0"], ["--curriculum-stage-frames", "-1"]])
def test_bad_curriculum_settings_refuse_the_run_and_write_nothing(tmp_path: Path, bad: list[str]) -> None:
    run_dir = tmp_path / "run"
    out = subprocess.run(TRAIN + ["--curriculum", "GoToDoor", "--frames", "256", "--run-dir", str(run_dir), *bad],
                         capture_output=True, timeout=120)
    assert out.returncode == 2 and b"curriculum" in out.stderr and b"Traceback" not in out.stderr
    assert not (run_dir / "run.json").exists()


def test_a_linear_lr_schedule_is_saved_and_goes_on_after_resume(tmp_path: Path) -> None:
    """The lr is a function of the frames done and the budget, so a resumed run goes on where the
    stopped one was: the checkpoint holds the last update's lr, and run.json the schedule."""
    run_dir = tmp_path / "run"
    args = ["--env", "DoorKey5x5", "--lr", "1e-3", "--lr-schedule", "linear", "--run-dir", str(run_dir)]
    for frames, resume in ((512, []), (1024, ["--resume"])):
        done = subprocess.run(TRAIN + args + ["--frames", str(frames), *resume], capture_output=True, timeout=240)
        assert done.returncode == 0, done.stderr.decode()[-2000:]
        saved = load_checkpoint(run_dir)
        assert saved["state"].frames == frames
        # the last update began with frames - 256 done, of a budget of `frames`
        assert saved["optimizer"]["param_groups"][0]["lr"] == pytest.approx(1e-3 * (1 - (frames - 256) / frames), abs=1e-15)
    from lgrl_trainer.runs.checkpoint import read_run_file

    assert read_run_file(run_dir)["settings"]["ppo"]["lr_schedule"] == "linear"
