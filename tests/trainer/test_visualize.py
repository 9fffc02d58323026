"""`lgrl-trainer visualize`: an episode as a GIF, one frame per action plus the end."""

from __future__ import annotations

import importlib.util
import logging
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from lgrl_shared.grammar import make_subgoal
from lgrl_trainer.cli import main
from lgrl_trainer.grounding.executor import ScriptedExecutor
from lgrl_trainer.planning.local_planner import LocalPlanner
from lgrl_trainer.tools.visualize import MIN_WIDTH, Film, film_episode, make_env


def frames_of(path: Path) -> list[np.ndarray]:
    out = []
    with Image.open(path) as im:
        for i in range(im.n_frames):
            im.seek(i)
            out.append(np.asarray(im.convert("RGB")))
    return out


@pytest.mark.parametrize(
    ("env_id", "seed"),
    [("MiniGrid-KeyCorridorS3R1-v0", 0), ("MiniGrid-DoorKey-5x5-v0", 1), ("MiniGrid-UnlockPickup-v0", 2)],
)
def test_film_has_one_frame_per_action_and_the_end(env_id: str, seed: int) -> None:
    env = make_env(env_id, tile_size=16, max_steps=None)
    try:
        film, result = film_episode(env, seed, ScriptedExecutor(), LocalPlanner(), "full", run_id="test")
    finally:
        env.close()
    assert result.success, result
    assert len(film.frames) == result.steps + 1
    assert film.mission == env.unwrapped.mission
    # the grid changes under the captions: the agent moved
    assert not np.array_equal(np.asarray(film.frames[0]), np.asarray(film.frames[-1]))


def test_caption_shows_the_subgoal() -> None:
    film = Film(mission="pick up the purple ball")
    rgb = np.zeros((3 * 16, 7 * 16, 3), dtype=np.uint8)
    film.shoot(rgb, 0, make_subgoal("pick_up", "key", "yellow"))
    film.shoot(rgb, 0, make_subgoal("open", "door", "yellow"))
    film.shoot(rgb, 0, make_subgoal("open", "door", "yellow"))
    a, b, c = (np.asarray(f) for f in film.frames)
    assert a.shape[1] == MIN_WIDTH and a.shape[0] > rgb.shape[0]  # a band below the grid
    assert np.array_equal(b, c)  # same inputs, same frame
    band = slice(rgb.shape[0], None)
    assert not np.array_equal(a[band], b[band])  # another subgoal, another caption
    assert len(np.unique(a[band].reshape(-1, 3), axis=0)) > 2  # text was drawn


def test_cli_writes_a_solved_keycorridor_gif(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    out = tmp_path / "kc.gif"
    caplog.set_level(logging.INFO, logger="lgrl_trainer.tools.visualize")
    rc = main(["visualize", "--agent", "scripted", "--env", "KeyCorridorS3R1", "--seed", "0",
               "--out", str(out), "--tile-size", "16", "--require-success"])  # fmt: skip
    assert rc == 0
    frames = frames_of(out)
    assert len(frames) > 5
    assert out.stat().st_size < 1_000_000
    assert "solved in" in caplog.text
    with Image.open(out) as im:
        assert im.info.get("loop") == 0


def test_cli_cut_short_episode_fails_require_success(tmp_path: Path) -> None:
    out = tmp_path / "cut.gif"
    rc = main(["visualize", "--agent", "scripted", "--env", "KeyCorridorS3R1", "--seed", "0",
               "--out", str(out), "--tile-size", "8", "--max-steps", "3", "--require-success"])  # fmt: skip
    assert rc == 1
    assert len(frames_of(out)) == 4  # three actions, then the end


def test_cli_backend_other_than_rule_needs_a_planner_url(tmp_path: Path) -> None:
    rc = main(["visualize", "--agent", "scripted", "--env", "KeyCorridorS3R1", "--backend", "deepseek",
               "--out", str(tmp_path / "x.gif")])  # fmt: skip
    assert rc == 2
    assert not (tmp_path / "x.gif").exists()


def test_cli_checkpoint_that_is_not_a_run_dir(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    rc = main(["visualize", "--checkpoint", str(tmp_path / "no-such-run"), "--env", "KeyCorridorS3R1",
               "--out", str(tmp_path / "x.gif")])  # fmt: skip
    assert rc == 2
    if importlib.util.find_spec("lgrl_trainer.runs.policy_agent") is None:
        assert "use --agent scripted" in caplog.text
    else:
        assert "no such run dir" in caplog.text


def test_agent_and_checkpoint_exclude_each_other(tmp_path: Path) -> None:
    with pytest.raises(SystemExit):
        main(["visualize", "--agent", "scripted", "--checkpoint", str(tmp_path), "--env", "KeyCorridorS3R1"])


def test_unknown_env_says_so(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    assert main(["visualize", "--agent", "scripted", "--env", "MiniGrid-Nope-v0", "--out", str(tmp_path / "x.gif")]) == 2
    assert "MiniGrid-Nope-v0" in caplog.text


def test_cli_films_a_trained_checkpoint(tmp_path: Path) -> None:
    """--checkpoint: a (briefly) trained lgrl policy acts; every frame is written."""
    run_dir = tmp_path / "run"
    rc = main(["train", "--env", "MiniGrid-DoorKey-5x5-v0", "--method", "lgrl", "--frames", "512", "--num-envs", "8",
               "--rollout-len", "32", "--no-concurrent", "--no-tensorboard", "--run-dir", str(run_dir)])  # fmt: skip
    assert rc == 0
    out = tmp_path / "policy.gif"
    rc = main(["visualize", "--checkpoint", str(run_dir), "--env", "MiniGrid-DoorKey-5x5-v0", "--seed", "0",
               "--max-steps", "20", "--tile-size", "8", "--out", str(out)])  # fmt: skip
    assert rc == 0
    assert len(frames_of(out)) == 21  # 20 actions (cut short at --max-steps) and the last state
