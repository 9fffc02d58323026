"""An LLM measurement unit in chunks (lgrl_trainer.tools.llm_units), on a real planner with the
rule backend: cut off after a chunk it goes on from there, and its figures are the one-chunk
unit's."""

from __future__ import annotations

import json
from pathlib import Path

from lgrl_trainer.tools.llm_units import Unit


def _unit(tmp_path: Path, name: str, chunk: int) -> Unit:
    return Unit(out=tmp_path / "out" / f"{name}.json", env_id="BabyAI-GoToObj-v0", episodes=4, seed=3, backend="rule",
                planner_env={}, labels={"cell": name}, chunk_episodes=chunk)


def test_a_unit_cut_off_after_a_chunk_resumes_there_and_matches_one_chunk(tmp_path: Path) -> None:
    work = tmp_path / "work"
    whole = _unit(tmp_path, "whole", 4).run(work)
    chunked = _unit(tmp_path, "chunked", 2)
    first = chunked.run(work)
    chunk_files = sorted((work / "chunked").glob("chunk-*.json"))
    assert [p.name for p in chunk_files] == ["chunk-00000-2.json", "chunk-00002-2.json"]
    # Cut off during the second chunk: its JSON and the unit's are missing, the first chunk's stays.
    chunk_files[1].unlink()
    chunked.out.unlink()
    kept = chunk_files[0].stat().st_mtime_ns
    again = chunked.run(work)
    assert chunk_files[0].stat().st_mtime_ns == kept and chunk_files[1].exists()
    for key in ("episodes", "success_rate", "avg_steps", "avg_steps_success", "planner_calls_per_episode", "ci95", "decisions"):
        assert again[key] == first[key] == whole[key], key
    assert again["seed"] == 3 and again["cell"] == "chunked"
    assert json.loads(chunked.out.read_text())["episodes"] == 4
    assert chunked.run(work) == again  # done: read back, nothing run
