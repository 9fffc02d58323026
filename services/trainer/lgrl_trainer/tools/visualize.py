"""`lgrl-trainer visualize`: one episode as a GIF, with the mission and the current subgoal
written under every frame.

The episode runs through the same loop as evaluation (`episodes.run_episode`): the planner is
asked at subgoal boundaries only, and the agent, scripted executor or trained policy, acts on
the subgoal it is given. A wrapper around the agent films each step just before the agent acts,
so every frame shows the world the action was chosen in and the subgoal it was chosen for.
Frames are Minigrid's own rgb render (render_mode="rgb_array", agent view highlighted).
"""

from __future__ import annotations

import argparse
import logging
import textwrap
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import minigrid  # noqa: F401  (registers the MiniGrid-* and BabyAI-* envs)
import numpy as np
from PIL import Image, ImageDraw, ImageFont

from lgrl_shared.schemas import Subgoal
from lgrl_trainer.grounding.tracker import SubgoalTracker
from lgrl_trainer.grounding.world import base_env
from lgrl_trainer.planning.interface import Planner
from lgrl_trainer.rl.config import resolve_env_id
from lgrl_trainer.runs.episodes import Agent, EpisodeResult, run_episode

log = logging.getLogger(__name__)

CAPTION_BG = (24, 26, 33)
CAPTION_FG = (235, 237, 242)
CAPTION_DIM = (150, 156, 170)
CAPTION_OK = (120, 210, 140)
CAPTION_BAD = (235, 120, 110)
MIN_WIDTH = 360  # small grids (KeyCorridorS3R1 is 7x3) still get a readable caption
PAD = 6


class VisualizeError(RuntimeError):
    """A visualize run that cannot start; the message says what to change."""


@dataclass
class Film:
    """Frames of one episode, each with its caption band."""

    mission: str
    font_size: int = 13
    frames: list[Image.Image] = field(default_factory=list)

    def __post_init__(self) -> None:
        try:
            self._font = ImageFont.load_default(size=self.font_size)
        except TypeError:  # Pillow < 10.1: the fixed bitmap font
            self._font = ImageFont.load_default()
        self._line_h = self.font_size + 4

    def shoot(self, rgb: np.ndarray, step: int, subgoal: Subgoal | None, note: str | None = None, ok: bool | None = None) -> None:
        grid = Image.fromarray(rgb)
        width = max(grid.width, MIN_WIDTH)
        lines: list[tuple[str, tuple[int, int, int]]] = []
        chars = max(20, int((width - 2 * PAD) / (self.font_size * 0.55)))
        for label, text, colour in (
            ("mission", self.mission, CAPTION_FG),
            ("subgoal", subgoal.text if subgoal is not None else "(asking the planner)", CAPTION_FG),
        ):
            wrapped = textwrap.wrap(f"{label}: {text}", width=chars) or [f"{label}:"]
            lines += [(line, colour) for line in wrapped]
        status = note or f"step {step}"
        lines.append((status, CAPTION_DIM if ok is None else (CAPTION_OK if ok else CAPTION_BAD)))
        frame = Image.new("RGB", (width, grid.height + PAD * 2 + self._line_h * len(lines)), CAPTION_BG)
        frame.paste(grid, ((width - grid.width) // 2, 0))
        draw = ImageDraw.Draw(frame)
        y = grid.height + PAD
        for line, colour in lines:
            draw.text((PAD, y), line, fill=colour, font=self._font)
            y += self._line_h
        self.frames.append(frame)

    def save(self, path: Path, fps: float, hold_last_s: float = 2.0) -> None:
        if not self.frames:
            raise VisualizeError("no frames to save: the episode ended before the first step")
        # All frames on one canvas size (captions may wrap to different heights).
        w = max(f.width for f in self.frames)
        h = max(f.height for f in self.frames)
        canvas = []
        for f in self.frames:
            c = Image.new("RGB", (w, h), CAPTION_BG)
            c.paste(f, (0, 0))
            canvas.append(c)
        frame_ms = int(round(1000.0 / fps))
        durations = [frame_ms] * (len(canvas) - 1) + [int(hold_last_s * 1000)]
        path.parent.mkdir(parents=True, exist_ok=True)
        canvas[0].save(path, format="GIF", save_all=True, append_images=canvas[1:], duration=durations, loop=0, optimize=True)


@dataclass
class FilmedAgent:
    """An Agent that films the env before each action, then lets the inner agent act."""

    inner: Agent
    film: Film
    env: gym.Env
    step: int = 0
    last_subgoal: Subgoal | None = None

    def reset(self, env, obs) -> None:
        self.step = 0
        self.inner.reset(env, obs)

    def act(self, env, obs, subgoal: Subgoal | None, plan: Sequence[Subgoal]) -> int:
        self.film.shoot(self.env.render(), self.step, subgoal)
        self.step += 1
        self.last_subgoal = subgoal
        return self.inner.act(env, obs, subgoal, plan)


def add_arguments(p: argparse.ArgumentParser) -> None:
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--checkpoint", metavar="RUN_DIR", help="a trained policy: the run dir of `lgrl-trainer train`")
    who.add_argument("--agent", choices=("scripted",), help="scripted: the shortest-path executor following the planner")
    p.add_argument("--env", required=True, help="env id or short name (e.g. KeyCorridorS3R3)")
    p.add_argument("--seed", type=int, default=0, help="episode seed (default 0)")
    p.add_argument("--out", type=Path, default=Path("episode.gif"), help="GIF to write (default episode.gif)")
    p.add_argument("--planner-url", default=None, help="planner service; without it the in-process rule planner")
    p.add_argument("--planner-token", default=None, help="bearer token, if the planner service has tokens set")
    p.add_argument("--backend", default=None, help="planner backend to ask (service only; default: its own)")
    p.add_argument("--subgoals", choices=("full", "partial"), default="full", help="what the planner (and the executor) see")
    p.add_argument("--tile-size", type=int, default=24, help="pixels per grid cell (default 24)")
    p.add_argument("--fps", type=float, default=5.0, help="frames per second of the GIF (default 5)")
    p.add_argument("--max-steps", type=int, default=None, help="cut the episode after this many steps (default: the env's limit)")
    p.add_argument("--require-success", action="store_true", help="exit 1 (GIF still written) when the episode is not solved")


def _scripted_agent(observability: str) -> Agent:
    from lgrl_trainer.grounding.executor import ScriptedExecutor

    return ScriptedExecutor(observability=observability)


def _policy_agent(run_dir: str, seed: int) -> Agent:
    try:
        from lgrl_trainer.runs.policy_agent import PolicyAgent
    except ModuleNotFoundError as exc:
        if exc.name != "lgrl_trainer.runs.policy_agent":
            raise
        raise VisualizeError("--checkpoint needs the trained-policy agent (lgrl_trainer.runs.policy_agent), which this build lacks; "
                             "use --agent scripted") from exc
    if not Path(run_dir).is_dir():
        raise VisualizeError(f"--checkpoint {run_dir}: no such run dir (give the --run-dir of `lgrl-trainer train`)")
    # sampled actions, as in training and as `eval` does by default (greedy policies can loop)
    return PolicyAgent(run_dir, greedy=False, seed=seed)


def _planner(args: argparse.Namespace, run_id: str) -> Planner:
    if args.planner_url:
        from lgrl_trainer.planning.planner_client import HttpPlanner

        return HttpPlanner(args.planner_url, run_id=run_id, backend=args.backend, token=args.planner_token, outage_deadline_s=30.0)
    if args.backend not in (None, "rule"):
        raise VisualizeError(f"--backend {args.backend} needs --planner-url: the in-process planner has only 'rule'")
    from lgrl_trainer.planning.local_planner import LocalPlanner

    if args.checkpoint:  # the subgoals the policy was trained with
        from lgrl_trainer.planning.local_planner import run_rule_options
        from lgrl_trainer.runs.checkpoint import read_run_file

        return LocalPlanner(run_rule_options(read_run_file(Path(args.checkpoint))["settings"]))
    return LocalPlanner()


def make_env(env_id: str, tile_size: int, max_steps: int | None) -> gym.Env:
    kwargs: dict = {"render_mode": "rgb_array", "tile_size": tile_size}
    if max_steps is not None:
        kwargs["max_steps"] = max_steps
    try:
        return gym.make(env_id, **kwargs)
    except gym.error.Error as exc:
        raise VisualizeError(f"cannot make env {env_id!r}: {exc}") from exc


def film_episode(env: gym.Env, seed: int, agent: Agent, planner: Planner, observability: str,
                 run_id: str, backend: str | None = None) -> tuple[Film, EpisodeResult]:
    """Run one episode, filming each step; the last frame says how it ended."""
    env.reset(seed=seed)  # the mission is known only after a reset; run_episode resets again, same seed
    film = Film(mission=base_env(env).mission)
    filmed = FilmedAgent(agent, film, env)
    tracker = SubgoalTracker(reward_mode="minigrid", observability=observability)
    result = run_episode(env, seed, filmed, tracker, planner, run_id=run_id, backend=backend)
    verdict = f"solved in {result.steps} steps" if result.success else f"not solved ({result.steps} steps)"
    film.shoot(env.render(), result.steps, filmed.last_subgoal, note=verdict, ok=result.success)
    return film, result


def run(args: argparse.Namespace) -> int:
    env_id = resolve_env_id(args.env)
    run_id = f"visualize-{env_id}-seed{args.seed}"[:128]
    try:
        agent = _scripted_agent(args.subgoals) if args.agent == "scripted" else _policy_agent(args.checkpoint, args.seed)
        env = make_env(env_id, args.tile_size, args.max_steps)
        planner = _planner(args, run_id)
    except VisualizeError as exc:
        log.error("%s", exc)
        return 2
    try:
        film, result = film_episode(env, args.seed, agent, planner, args.subgoals, run_id, args.backend)
        film.save(args.out, fps=args.fps)
    finally:
        planner.close()
        env.close()
    size_kb = args.out.stat().st_size / 1024
    log.info("%s seed %d: %s in %d steps, %d planner calls; %d frames -> %s (%.0f KiB)", env_id, args.seed,
             "solved" if result.success else "not solved", result.steps, result.planner_calls, len(film.frames), args.out, size_kb)
    for error, count in Counter(result.planner_errors).most_common(3):
        log.warning("planner error (%d times): %s", count, error)
    return 1 if args.require_success and not result.success else 0
