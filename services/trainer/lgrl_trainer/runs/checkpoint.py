"""Run directories and checkpoints.

A run directory holds `run.json` (run_id, settings; written once), `checkpoint.pt` (the last
checkpoint), `log.csv` and `tb/`. A checkpoint is written to a temporary file, fsynced, and
moved over the old one with os.replace, so a crash (even SIGKILL) mid-write leaves the previous
checkpoint intact; `--resume` loads it and continues the same run.
"""

from __future__ import annotations

import json
import logging
import os
import random
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

log = logging.getLogger(__name__)

CHECKPOINT_NAME = "checkpoint.pt"
EMBEDDING_KEY = "word_embedding.weight"  # lgrl_trainer.rl.model.ACModel's word embedding in a state dict
UNK_ROW = 1  # lgrl_shared.vocab.UNK_ID
RUN_FILE = "run.json"


@dataclass
class TrainState:
    """Counters that a resumed run continues from."""

    frames: int = 0
    update: int = 0
    episodes: int = 0
    stage: int = 0
    """curriculum stage index."""
    stage_start_frames: int = 0
    """frames when the current stage began (checkpoints from before this field: 0)."""
    env_episodes: dict[str, int] = field(default_factory=dict)
    """episodes ended per env, in a run that logs each env on its own (checkpoints from before
    this field: counted from the resume)."""
    windows: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    """the rolling windows of settled episodes at the checkpoint, oldest first, each episode as
    `Episode`'s fields: "" for the run's own, and each env id for that env's (checkpoints from
    before this field: the windows start empty on resume)."""
    stage_results: list[bool] = field(default_factory=list)
    """the curriculum's window of the current stage's successes, oldest first."""
    rehearsal_open_stage: int | None = None
    """the stage on which rehearsal has opened (--curriculum-rehearsal-after)."""


def new_run_id() -> str:
    return f"run-{uuid.uuid4().hex[:12]}"


def write_run_file(run_dir: Path, run_id: str, settings: dict[str, Any]) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    _atomic_write_bytes(run_dir / RUN_FILE, json.dumps({"run_id": run_id, "settings": settings}, indent=2).encode())


def read_run_file(run_dir: Path) -> dict[str, Any]:
    path = run_dir / RUN_FILE
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist: {run_dir} is not a run directory (train without --resume first)")
    return json.loads(path.read_text())


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def rng_states() -> dict[str, Any]:
    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}


def set_rng_states(states: dict[str, Any]) -> None:
    random.setstate(states["python"])
    np.random.set_state(states["numpy"])
    torch.set_rng_state(states["torch"])


def save_checkpoint(
    run_dir: Path,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    state: TrainState,
    extra: dict[str, Any] | None = None,
) -> Path:
    from lgrl_shared.vocab import VOCAB

    payload = {
        "vocab": {"version": VOCAB.version, "fingerprint": VOCAB.fingerprint},
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "state": state.__dict__.copy(),
        "rng": rng_states(),
        "extra": extra or {},
    }
    path = run_dir / CHECKPOINT_NAME
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        torch.save(payload, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(run_dir)
    return path


def load_checkpoint(run_dir: Path) -> dict[str, Any]:
    path = run_dir / CHECKPOINT_NAME
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}: nothing to resume or evaluate")
    # weights_only=False: the payload holds RNG states (numpy arrays, tuples) we wrote ourselves.
    payload = torch.load(path, map_location="cpu", weights_only=False)
    payload["state"] = TrainState(**payload["state"])
    return payload


def check_vocab(payload: dict[str, Any], run_dir: Path, allow_growth: bool = True) -> None:
    """Token ids in the checkpoint's embedding must mean the same words as now.

    A checkpoint of an older vocabulary of which this one is an extension (words are only ever
    appended) still loads when `allow_growth`: its embedding gets a row per new word, a copy of
    the <unk> row, so the policy reads those words exactly as it read them before (as <unk>),
    and a warning names them. Resuming training needs the same vocabulary (the optimizer state
    has the old shapes)."""
    from lgrl_shared.vocab import VOCAB

    saved = payload.get("vocab")
    if saved is None or saved["fingerprint"] == VOCAB.fingerprint:
        return
    weights = payload.get("model", {}).get(EMBEDDING_KEY)
    rows = int(weights.shape[0]) if weights is not None else len(VOCAB)
    if allow_growth and rows < len(VOCAB) and VOCAB.prefix_fingerprint(rows) == saved["fingerprint"]:
        extra = torch.zeros(len(VOCAB) - rows, weights.shape[1], dtype=weights.dtype)
        payload["model"][EMBEDDING_KEY] = torch.cat([weights, extra + weights[UNK_ROW]], dim=0)
        new_words = VOCAB.words[rows:]
        log.warning("%s was trained with vocabulary %s (%d tokens); this build has %s, whose %d newer words it reads as "
                    "<unk>: %s", run_dir, saved["version"], rows, VOCAB.version, len(new_words), ", ".join(new_words))
        return
    raise ValueError(
        f"the checkpoint in {run_dir} was trained with vocabulary {saved['version']} ({saved['fingerprint']}), "
        f"this build has {VOCAB.version} ({VOCAB.fingerprint}): its token ids would mean other words"
    )