"""The JSON result files the tools write (experiment tables and markers, LLM measurement units):
whole or not at all, so that a run killed mid-write leaves no half file a rerun would trust."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def write_json(path: Path, data: dict[str, Any]) -> None:
    """`data` as indented JSON at `path`, through a temporary file moved over it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    tmp.replace(path)
