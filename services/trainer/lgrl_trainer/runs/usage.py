"""Errors a user of `lgrl-trainer` can cause, and the checks that find them before any work starts.

`lgrl_trainer.cli.main` prints a UsageError as one line on stderr and exits with code 2, never a
traceback: an unknown env or short name, a missing run directory or checkpoint, a bad flag value,
an env whose missions the planner cannot read (lgrl_trainer.grounding.missions).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

EXIT_USAGE = 2


class UsageError(ValueError):
    """A mistake on the command line; the message says what and what to do instead."""


def check_env_ids(env_ids: Iterable[str]) -> list[str]:
    """The full ids of `env_ids` (short names resolved); UsageError for an unknown one."""
    import gymnasium as gym
    import minigrid  # noqa: F401  (registers the MiniGrid and BabyAI envs)

    from lgrl_trainer.rl.config import ENV_ALIASES, resolve_env_id

    ids = [resolve_env_id(e) for e in env_ids if e.strip()]
    if not ids:
        raise UsageError("--env names no env")
    unknown = [e for e in ids if e not in gym.registry]
    if unknown:
        raise UsageError(
            f"unknown env {', '.join(unknown)}; use a gymnasium id (MiniGrid-..., BabyAI-...) "
            f"or a short name: {', '.join(sorted(ENV_ALIASES))}"
        )
    return ids


def check_run_dir(run_dir: str | Path, *, checkpoint: bool) -> Path:
    """`run_dir` as a Path; UsageError when it holds no run (or, with `checkpoint`, no weights)."""
    from lgrl_trainer.runs.checkpoint import CHECKPOINT_NAME, RUN_FILE

    path = Path(run_dir)
    if not (path / RUN_FILE).exists():
        raise UsageError(f"{path} is not a run directory (no {RUN_FILE}): train a run there first")
    if checkpoint and not (path / CHECKPOINT_NAME).exists():
        raise UsageError(f"{path} holds no checkpoint yet ({CHECKPOINT_NAME}): let its training save one first")
    return path


def check_plannable(env_ids: Iterable[str]) -> None:
    """UsageError naming the first env whose missions the planner cannot read."""
    from lgrl_trainer.grounding.missions import MissionRefused, check_missions

    try:
        check_missions(env_ids)
    except MissionRefused as exc:
        raise UsageError(str(exc)) from None
