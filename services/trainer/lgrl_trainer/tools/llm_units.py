"""The units of the LLM measurements (`python -m lgrl_trainer.llm_eval`) and their figures.

A unit is one `lgrl-trainer eval` of one env against one planner configuration. It runs in
chunks of CHUNK_EPISODES episodes (seeds seed.., seed+CHUNK..), each against a planner of its own
(a fresh data dir under the work dir), and each chunk writes its evaluation and the trimmed traces
of its decisions to a record of its own as soon as it ends. The records sit beside the unit's
JSON (`<out dir>/chunks/<unit>/chunk-FIRST-N.json.gz`, a few hundred bytes a decision before
compression), so they are committed with the results: a unit cut off part way (a crash, the end
of a machine's loan) is resumed from its last finished chunk in any clone, and a finished unit can
be taken on to more episodes without measuring its first ones again. A slow model makes a
200-episode unit take hours. When
every chunk is done, the unit's figures are the chunks' evaluations merged (success, steps and
planner calls weighted by episodes, the Wilson interval again) and the decision figures over all
their traces, and the unit's own JSON is written. Every figure comes from the planner's traces.
"""

from __future__ import annotations

import json
import logging
import shutil
import statistics
import subprocess
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx

from lgrl_shared.processes import run_child
from lgrl_trainer.planning.planner_process import PlannerProcess, console_script
from lgrl_trainer.tools.evaluate import wilson_interval
from lgrl_trainer.tools.json_files import read_json_gz, write_json, write_json_gz

log = logging.getLogger(__name__)

TRACE_PAGE = 500
FIRST_ANSWER_UNUSABLE = "answer 1 unusable"
CHUNK_EPISODES = 25
SCRIPTED_LANES = 1
TRACE_FIELDS = ("id", "cached", "valid", "backend", "latency_ms")
ATTEMPT_FIELDS = ("backend", "ok", "errors", "error", "prompt_tokens", "completion_tokens")


# --- figures from traces ------------------------------------------------------------------------


def fetch_traces(url: str) -> list[dict[str, Any]]:
    """Every decision the planner at `url` traced, oldest first."""
    out: list[dict[str, Any]] = []
    cursor: str | None = None
    with httpx.Client(base_url=url, timeout=60.0) as client:
        while True:
            params: dict[str, Any] = {"limit": TRACE_PAGE, **({"cursor": cursor} if cursor else {})}
            page = client.get("/v1/traces", params=params).raise_for_status().json()
            out.extend(page["traces"])
            cursor = page.get("next_cursor")
            if not cursor:
                return out[::-1]


def model_attempt(trace: dict[str, Any], model_backend: str) -> dict[str, Any] | None:
    return next((a for a in trace.get("attempts") or [] if a.get("backend") == model_backend), None)


def percentile(values: Sequence[float], q: float) -> float | None:
    """The q-th percentile (0-100) by linear interpolation; None for no values."""
    if not values:
        return None
    ordered = sorted(values)
    pos = (len(ordered) - 1) * q / 100.0
    lo = int(pos)
    hi = min(lo + 1, len(ordered) - 1)
    return ordered[lo] + (ordered[hi] - ordered[lo]) * (pos - lo)


def _first_reason(attempt: dict[str, Any]) -> str:
    for e in attempt.get("errors") or []:
        if e.startswith(FIRST_ANSWER_UNUSABLE):
            return e.removeprefix(FIRST_ANSWER_UNUSABLE + ": ")[:60]
    return (attempt.get("error") or "?")[:60]


def decision_stats(traces: list[dict[str, Any]], model_backend: str) -> dict[str, Any]:
    """Model figures of one unit's traces. A cached decision repeats an earlier valid answer of
    the model (only the primary backend's valid answers are cached), so it counts in the
    decisions and the model's share, and not in valid share, latency or tokens, which are over
    the decisions the model was actually asked."""
    asked = [(t, a) for t in traces if not t["cached"] and (a := model_attempt(t, model_backend)) is not None]
    valid = [(t, a) for t, a in asked if a.get("ok") and t["valid"]]
    first_ok = [t for t, a in valid if not any(e.startswith(FIRST_ANSWER_UNUSABLE) for e in a.get("errors") or [])]
    by_model = [t for t in traces if t["backend"] == model_backend and t["valid"]]
    latencies = [t["latency_ms"] for t, _ in asked]
    clean = {t["id"] for t in first_ok}
    failures = Counter(_first_reason(a) for t, a in asked if t["id"] not in clean)
    n = len(asked)
    return {
        "decisions": len(traces),
        "cached": sum(1 for t in traces if t["cached"]),
        "model_calls": n,
        "valid_share": len(valid) / n if n else None,
        "first_answer_valid_share": len(first_ok) / n if n else None,
        "model_share": len(by_model) / len(traces) if traces else None,
        "latency_ms_p50": percentile(latencies, 50),
        "latency_ms_p95": percentile(latencies, 95),
        "prompt_tokens_mean": statistics.fmean(a["prompt_tokens"] for _, a in asked) if n else None,
        "completion_tokens_mean": statistics.fmean(a["completion_tokens"] for _, a in asked) if n else None,
        "top_failures": failures.most_common(5),
    }


# --- units --------------------------------------------------------------------------------------



def trim_trace(trace: dict[str, Any], chunk: int) -> dict[str, Any]:
    """What decision_stats reads of a trace, its id made unique across the unit's chunks."""
    out = {k: trace.get(k) for k in TRACE_FIELDS}
    out["id"] = f"{chunk}:{trace.get('id')}"
    out["attempts"] = [{k: a.get(k) for k in ATTEMPT_FIELDS} for a in trace.get("attempts") or []]
    return out


def merge_evals(parts: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One evaluation from the evaluations of consecutive seed ranges of the same env and agent."""
    if not parts:
        raise ValueError("no evaluations to merge")
    n = sum(p["episodes"] for p in parts)
    wins = [round(p["success_rate"] * p["episodes"]) for p in parts]
    won = sum(wins)
    merged = dict(parts[0])
    merged.update(
        episodes=n,
        success_rate=won / n,
        avg_steps=sum(p["avg_steps"] * p["episodes"] for p in parts) / n,
        avg_steps_success=(sum(p["avg_steps_success"] * w for p, w in zip(parts, wins) if w) / won) if won else None,
        planner_calls_per_episode=sum(p["planner_calls_per_episode"] * p["episodes"] for p in parts) / n,
        ci95=list(wilson_interval(won, n)),
        planner_errors=sum(p.get("planner_errors") or 0 for p in parts),
        wall_s=sum(p["wall_s"] for p in parts),
        seed=min(p["seed"] for p in parts),
    )
    return merged


# --- units --------------------------------------------------------------------------------------


def read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _fresh_dir(path: Path) -> Path:
    if path.exists():
        shutil.rmtree(path)  # a chunk cut off part way starts again: no figure mixes two runs
    path.mkdir(parents=True)
    return path


def _eval(url: str, env_id: str, episodes: int, seed: int, out: Path, backend: str | None, checkpoint: str | None,
          observability: str = "partial") -> dict[str, Any]:
    cmd = [console_script("lgrl-trainer"), "--log-level", "WARNING", "eval", "--env", env_id, "--episodes", str(episodes),
           "--seed", str(seed), "--observability", observability, "--planner-url", url, "--json", str(out)]
    # One episode at a time: the llama.cpp server decodes one request at a time, so more lanes
    # would not add throughput, only queue their requests in it, and each decision's latency
    # would then be mostly waiting (16 lanes: p50 20 s for a 1.4 s decision). A checkpoint's
    # episodes without --batch run one at a time too.
    cmd += ["--checkpoint", checkpoint] if checkpoint else ["--agent", "scripted", "--lanes", str(SCRIPTED_LANES)]
    cmd += ["--backend", backend] if backend else []
    log.info("$ %s", " ".join(cmd))
    run_child(cmd, stdout=subprocess.DEVNULL)
    return json.loads(out.read_text())


@dataclass(frozen=True)
class Unit:
    """One evaluation of one env against one planner configuration, written to `out`."""

    out: Path
    env_id: str
    episodes: int
    seed: int
    backend: str  # the chain's head, asked for by every request
    planner_env: dict[str, str]
    labels: dict[str, Any]
    checkpoint: str | None = None
    chunk_episodes: int = CHUNK_EPISODES
    observability: str = "partial"
    """what the planner (and a scripted executor) see: the world as the agent has seen it, or all of it."""

    def done(self) -> bool:
        data = read_json(self.out)
        return data is not None and data.get("episodes") == self.episodes

    def chunks(self) -> list[tuple[int, int]]:
        """(first episode, episodes) of each chunk."""
        return [(start, min(self.chunk_episodes, self.episodes - start)) for start in range(0, self.episodes, self.chunk_episodes)]

    def run(self, work: Path) -> dict[str, Any]:
        if self.done():
            log.info("done already: %s", self.out)
            return read_json(self.out) or {}
        parts = [self._chunk(work / self.out.stem, start, n) for start, n in self.chunks()]
        traces = [t for p in parts for t in p["traces"]]
        result = merge_evals([p["eval"] for p in parts])
        stats = decision_stats(traces, self.backend)
        row = {**self.labels, **result, **stats}
        row["decisions_per_s"] = stats["decisions"] / result["wall_s"] if result.get("wall_s") else None
        write_json(self.out, row)
        log.info("%s: success %.3f, valid %s, %s decisions", self.out.name, result["success_rate"], stats["valid_share"], stats["decisions"])
        return row

    @property
    def records(self) -> Path:
        """Where the unit's finished chunks are recorded: beside its JSON, committed with it."""
        return self.out.parent / "chunks" / self.out.stem

    def _chunk(self, work_dir: Path, start: int, n: int) -> dict[str, Any]:
        """One chunk's evaluation and trimmed traces: from its record if it finished before, else
        run now (its planner's data under `work_dir`)."""
        name = f"chunk-{start:05d}-{n}"
        path = self.records / f"{name}.json.gz"
        if (done := read_json_gz(path)) is not None:
            return done
        if (legacy := read_json(work_dir / f"{name}.json")) is not None:  # where records were kept before
            write_json_gz(path, legacy)
            return legacy
        data_dir = _fresh_dir(work_dir / f"chunk-{start:05d}")
        with PlannerProcess(data_dir, backend=self.backend, env=self.planner_env, log_level="WARNING") as planner:
            result = _eval(planner.url, self.env_id, n, self.seed + start, data_dir / "eval.json", self.backend, self.checkpoint,
                           self.observability)
            traces = [trim_trace(t, start) for t in fetch_traces(planner.url)]
        part = {"eval": result, "traces": traces}
        write_json_gz(path, part)
        log.info("%s: episodes %d-%d done", self.out.stem, start, start + n - 1)
        return part
