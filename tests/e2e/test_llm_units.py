"""An LLM measurement unit in chunks (lgrl_trainer.tools.llm_units), on a real planner with the
rule backend: cut off after a chunk it goes on from there, in another work dir too (its chunk
records sit beside its JSON), and its figures are the one-chunk unit's."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

from lgrl_trainer.tools.json_files import read_json_gz
from lgrl_trainer.tools.llm_units import Unit


def _unit(tmp_path: Path, name: str, chunk: int) -> Unit:
    return Unit(out=tmp_path / "out" / f"{name}.json", env_id="BabyAI-GoToObj-v0", episodes=4, seed=3, backend="rule",
                planner_env={}, labels={"cell": name}, chunk_episodes=chunk)


def test_a_unit_cut_off_after_a_chunk_resumes_there_and_matches_one_chunk(tmp_path: Path) -> None:
    work = tmp_path / "work"
    whole = _unit(tmp_path, "whole", 4).run(work)
    chunked = _unit(tmp_path, "chunked", 2)
    first = chunked.run(work)
    chunk_files = sorted(chunked.records.glob("chunk-*"))
    assert chunked.records == tmp_path / "out" / "chunks" / "chunked"
    assert [p.name for p in chunk_files] == ["chunk-00000-2.json.gz", "chunk-00002-2.json.gz"]
    assert read_json_gz(chunk_files[0])["eval"]["episodes"] == 2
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


def test_a_unit_goes_on_in_a_fresh_work_dir_and_adopts_a_chunk_kept_in_the_old_place(tmp_path: Path) -> None:
    first = _unit(tmp_path, "moved", 2)
    done = first.run(tmp_path / "work")
    # Another clone: no work dir, the records committed beside the JSON; the unit taken on to 6.
    shutil.rmtree(tmp_path / "work")
    longer = dataclasses.replace(first, episodes=6)
    records = sorted(longer.records.glob("chunk-*"))
    kept = [p.stat().st_mtime_ns for p in records]
    more = longer.run(tmp_path / "work2")
    assert [p.stat().st_mtime_ns for p in records] == kept  # the first four episodes are not measured again
    assert more["episodes"] == 6 and more["decisions"] > done["decisions"]
    # A record left where chunks were kept before (the work dir's chunk-*.json) is read and moved beside the JSON.
    legacy = tmp_path / "work3" / "moved"
    legacy.mkdir(parents=True)
    record = read_json_gz(records[0])
    records[0].unlink()
    (legacy / "chunk-00000-2.json").write_text(json.dumps(record))
    longer.out.unlink()
    assert longer.run(tmp_path / "work3") == more
    assert read_json_gz(records[0]) == record
