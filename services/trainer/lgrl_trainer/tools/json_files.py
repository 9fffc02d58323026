"""The JSON result files the tools write (experiment tables and markers, LLM measurement units and
their chunk records): whole or not at all, so that a run killed mid-write leaves no half file a
rerun would trust."""

from __future__ import annotations

import gzip
import json
from pathlib import Path
from typing import Any


def _replace_with(path: Path, data: bytes) -> None:
    """`data` at `path`, through a temporary file moved over it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    tmp.replace(path)


def write_json(path: Path, data: dict[str, Any]) -> None:
    """`data` as indented JSON at `path`."""
    _replace_with(path, (json.dumps(data, indent=2) + "\n").encode())


def write_json_gz(path: Path, data: dict[str, Any]) -> None:
    """`data` as compact, gzip-compressed JSON at `path`, byte for byte the same for the same data
    (sorted keys, no mtime in the gzip header)."""
    raw = json.dumps(data, separators=(",", ":"), sort_keys=True).encode()
    _replace_with(path, gzip.compress(raw, mtime=0))


def read_json_gz(path: Path) -> dict[str, Any] | None:
    """What write_json_gz wrote, or None when it is missing or unreadable."""
    try:
        with gzip.open(path, "rt", encoding="utf-8") as f:
            return json.load(f)
    except (OSError, EOFError, ValueError):
        return None
