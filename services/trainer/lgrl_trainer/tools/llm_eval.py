"""A real language model in the loop: the local llama.cpp server's subgoals, measured.

    python -m lgrl_trainer.llm_eval measure [--modes json_schema,json_object,off] [--prompts compact,long]
        [--envs UnlockPickup,KeyCorridorS3R3,DoorKey-8x8,GoToObj] [--episodes 200] [--out results/llm]
    python -m lgrl_trainer.llm_eval prompts [--episodes 10] ...     # the prompts on the same decisions
    python -m lgrl_trainer.llm_eval agents --checkpoint RUN_DIR [--llm-backend local|deepseek|openai]
    python -m lgrl_trainer.llm_eval tables                          # the tables again from the JSONs

`measure` (issue 19, deliverable 4): the model alone, fallback off (`LGRL_PLANNER_FALLBACKS=none`):
for each structured-output mode and prompt, the scripted executor follows the model's subgoals on
each env (partial view, seeds 0..N-1). Figures per (mode, prompt, env): valid share of the model's
answers (after its one re-ask, and of its first answers), scripted success, decisions per second,
p50 / p95 latency of a model decision, prompt tokens.

`prompts` (deliverable 3): one fixed set of decisions, the boundaries of rule-planned scripted
episodes, asked of the model with each prompt (and mode): valid share, agreement with the rule
planner's subgoal, prompt tokens.

`agents` (deliverable 5, the paper's protocol at test time): a trained agent (`--checkpoint`)
evaluated with subgoals from the rule planner, from noisy-rule and from the LLM (fallback on), with
the share of decisions the LLM made. `--llm-backend deepseek` or `openai` uses a remote model (its
key in the planner's environment); `local` starts the llama.cpp server itself.

All three are resumable: each (cell, env) unit writes its JSON under --out when it is done and is
skipped on the next run, and a unit runs in chunks of 25 episodes that each keep their result
(`lgrl_trainer.tools.llm_units`), so a unit cut off part way goes on from its last finished chunk.
The figures come from the planner's own traces.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import re
import statistics
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx

from lgrl_shared.schemas import PlanError, PlanRequest, PlanResponse
from lgrl_trainer.planning.planner_process import PlannerProcess
from lgrl_trainer.tools.stopping import unwind_on_sigterm
from lgrl_trainer.tools.llm_units import (  # noqa: F401  (decision_stats, percentile: this module's API too)
    CHUNK_EPISODES, FIRST_ANSWER_UNUSABLE, Unit, decision_stats, model_attempt, percentile, read_json,
)

log = logging.getLogger(__name__)

DEMO_ENVS = ("MiniGrid-UnlockPickup-v0", "MiniGrid-KeyCorridorS3R3-v0", "MiniGrid-DoorKey-8x8-v0", "BabyAI-GoToObj-v0")
AGENT_ENVS = ("MiniGrid-KeyCorridorS3R3-v0", "BabyAI-GoToObj-v0", "MiniGrid-UnlockPickup-v0")
PROMPTS = {"compact": "lgrl-prompt-compact-v1", "long": "lgrl-prompt-v1"}
MODES = ("json_schema", "json_object", "off")


@dataclass(frozen=True)
class Cell:
    """One structured-output mode with one prompt."""

    mode: str
    prompt: str  # a key of PROMPTS

    @property
    def name(self) -> str:
        return f"{self.mode}__{self.prompt}"

    def planner_env(self, llm_url: str, *, fallback: bool) -> dict[str, str]:
        return {
            "LGRL_PLANNER_LOCAL_BASE_URL": llm_url,
            "LGRL_PLANNER_STRUCTURED_OUTPUT": self.mode,
            "LGRL_PLANNER_PROMPT_VERSION": PROMPTS[self.prompt],
            "LGRL_PLANNER_FALLBACKS": "rule" if fallback else "none",
            # A small CPU model answers in seconds; the defaults are for remote APIs.
            "LGRL_PLANNER_ATTEMPT_TIMEOUT_S": "60",
            "LGRL_PLANNER_TOTAL_DEADLINE_S": "120",
            "LGRL_PLANNER_MAX_TOKENS": "256",
        }


# --- the LLM server ----------------------------------------------------------------------------


@contextlib.contextmanager
def llm_endpoint(llm_url: str | None, work: Path, model: str, threads: int | None = None) -> Iterator[str]:
    """`llm_url` as it is, or a llama.cpp server of ours (`threads` CPU threads) for the duration."""
    if llm_url:
        yield llm_url
        return
    from lgrl_planner.llm_server import LocalLLMServer

    with LocalLLMServer(work / "llm", model=model, threads=threads) as server:
        yield server.base_url




# --- measure ------------------------------------------------------------------------------------


def measure_units(args: argparse.Namespace, llm_url: str) -> list[Unit]:
    units = []
    for mode in args.modes:
        for prompt in args.prompts:
            cell = Cell(mode, prompt)
            episodes = args.episodes if (mode, prompt) == tuple(args.full_cell) else args.other_episodes
            for env_id in args.envs:
                units.append(Unit(
                    out=args.out / "measure" / f"{cell.name}__{env_id}.json", env_id=env_id, episodes=episodes,
                    seed=args.seed, backend="local", planner_env=cell.planner_env(llm_url, fallback=False),
                    labels={"mode": mode, "prompt": PROMPTS[prompt], "fallback": False, "model": args.model},
                    chunk_episodes=args.chunk_episodes,
                ))
    return units


def run_measure(args: argparse.Namespace) -> int:
    work = args.work
    with llm_endpoint(args.llm_url, work, args.model, args.threads) as url:
        for unit in measure_units(args, url):
            unit.run(work / "measure")
    write_measure_table(args.out)
    return 0


def write_measure_table(out: Path) -> None:
    rows = [r for p in sorted((out / "measure").glob("*.json")) if (r := read_json(p))]
    lines = ["| mode | prompt | env | episodes | valid share | first answer valid | scripted success | decisions/s | p50 / p95 latency (s) | prompt tokens |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['mode']} | {_short(r['prompt'])} | {r['env']} | {r['episodes']} | {_pct(r['valid_share'])} "
            f"| {_pct(r['first_answer_valid_share'])} | {r['success_rate']:.3f} | {_num(r['decisions_per_s'], 2)} "
            f"| {_sec(r['latency_ms_p50'])} / {_sec(r['latency_ms_p95'])} | {_num(r['prompt_tokens_mean'], 0)} |"
        )
    (out / "measure.md").write_text("\n".join(lines) + "\n")
    (out / "measure.json").write_text(json.dumps({"rows": rows}, indent=2) + "\n")


def _short(prompt: str) -> str:
    return next((k for k, v in PROMPTS.items() if v == prompt), prompt)


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f}%"


def _num(x: float | None, digits: int) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def _sec(ms: float | None) -> str:
    return "-" if ms is None else f"{ms / 1000:.2f}"


# --- prompts on the same decisions --------------------------------------------------------------


class _Recorder:
    """The in-process rule planner, keeping every request it answered with its answer."""

    def __init__(self) -> None:
        from lgrl_trainer.planning.local_planner import LocalPlanner

        self._inner = LocalPlanner()
        self.decisions: list[dict[str, Any]] = []

    def plan_batch(self, requests: Sequence[PlanRequest]) -> list[PlanResponse | PlanError]:
        answers = self._inner.plan_batch(requests)
        for req, ans in zip(requests, answers):
            rule = getattr(ans, "subgoal", None)
            self.decisions.append({"request": req.model_dump(mode="json"), "rule": rule.text if rule else None})
        return answers

    def close(self) -> None:
        pass


def collect_decisions(envs: Sequence[str], episodes: int, seed: int) -> list[dict[str, Any]]:
    """The boundaries of rule-planned scripted episodes (partial view), distinct situations only."""
    from lgrl_trainer.grounding.executor import ScriptedExecutor
    from lgrl_trainer.tools.evaluate import evaluate_env

    recorder = _Recorder()
    for env_id in envs:
        evaluate_env(env_id, episodes, seed, "partial", ScriptedExecutor(observability="partial"), recorder)
    seen: set[str] = set()
    out = []
    for d in recorder.decisions:
        world = {k: v for k, v in d["request"]["world"].items() if k not in ("step", "max_steps")}
        key = json.dumps([world, d["request"]["history"]], sort_keys=True)
        if d["rule"] is not None and key not in seen:
            seen.add(key)
            out.append(d)
    return out


def ask_decisions(url: str, decisions: list[dict[str, Any]], done_path: Path) -> None:
    """Ask each decision once (appending one JSON line per answer to `done_path`), skipping those
    a previous run answered already."""
    done = {json.loads(line)["i"] for line in done_path.read_text().splitlines()} if done_path.exists() else set()
    with httpx.Client(base_url=url, timeout=300.0) as client, done_path.open("a") as sink:
        for i, d in enumerate(decisions):
            if i in done:
                continue
            body = {**d["request"], "run_id": "prompts", "episode_id": f"d-{i}", "request_id": None}
            t0 = time.perf_counter()
            reply = client.post("/v1/plan", json=body)
            row = {"i": i, "env": d["request"]["world"]["env_id"], "rule": d["rule"], "status": reply.status_code,
                   "seconds": time.perf_counter() - t0}
            data = reply.json()
            row["subgoal"] = data["subgoal"]["text"] if reply.status_code == 200 else None
            trace_id = data.get("trace_id")
            if trace_id:
                trace = client.get(f"/v1/traces/{trace_id}").json()
                attempt = model_attempt(trace, "local") or {}
                row.update(prompt_tokens=attempt.get("prompt_tokens"), completion_tokens=attempt.get("completion_tokens"),
                           first_ok=not any(e.startswith(FIRST_ANSWER_UNUSABLE) for e in attempt.get("errors") or []),
                           cached=trace.get("cached"))
            sink.write(json.dumps(row) + "\n")
            sink.flush()


def prompt_summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    n = len(rows)
    ok = [r for r in rows if r["status"] == 200]
    tokens = [r["prompt_tokens"] for r in rows if r.get("prompt_tokens")]
    return {
        "decisions": n,
        "valid_share": len(ok) / n if n else None,
        "first_answer_valid_share": sum(1 for r in ok if r.get("first_ok")) / n if n else None,
        "rule_agreement": sum(1 for r in ok if r["subgoal"] == r["rule"]) / n if n else None,
        "prompt_tokens_mean": statistics.fmean(tokens) if tokens else None,
        "seconds_p50": percentile([r["seconds"] for r in rows], 50),
    }


def run_prompts(args: argparse.Namespace) -> int:
    decisions_path = args.out / "prompts" / "decisions.json"
    decisions = (read_json(decisions_path) or {}).get("decisions")
    if not decisions:
        decisions = collect_decisions(args.envs, args.episodes, args.seed)
        decisions_path.parent.mkdir(parents=True, exist_ok=True)
        decisions_path.write_text(json.dumps({"episodes": args.episodes, "envs": args.envs, "decisions": decisions}) + "\n")
    log.info("%d distinct decisions", len(decisions))
    with llm_endpoint(args.llm_url, args.work, args.model, args.threads) as url:
        for mode in args.modes:
            for prompt in args.prompts:
                cell = Cell(mode, prompt)
                data_dir = args.work / "prompts" / cell.name
                data_dir.mkdir(parents=True, exist_ok=True)
                with PlannerProcess(data_dir, backend="local", env=cell.planner_env(url, fallback=False)) as planner:
                    ask_decisions(planner.url, decisions, args.out / "prompts" / f"{cell.name}.jsonl")
    write_prompts_table(args.out / "prompts")
    return 0


def write_prompts_table(folder: Path) -> None:
    lines = ["| mode | prompt | decisions | valid share | first answer valid | agreement with rule | prompt tokens | p50 s |",
             "|---|---|---|---|---|---|---|---|"]
    summary = {}
    for path in sorted(folder.glob("*.jsonl")):
        mode, prompt = path.stem.split("__")
        s = prompt_summary([json.loads(line) for line in path.read_text().splitlines() if line.strip()])
        summary[path.stem] = s
        lines.append(f"| {mode} | {prompt} | {s['decisions']} | {_pct(s['valid_share'])} | {_pct(s['first_answer_valid_share'])} "
                     f"| {_pct(s['rule_agreement'])} | {_num(s['prompt_tokens_mean'], 0)} | {_num(s['seconds_p50'], 2)} |")
    (folder / "summary.md").write_text("\n".join(lines) + "\n")
    (folder / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")


# --- agents: the paper's protocol ---------------------------------------------------------------


def checkpoint_rule_env(checkpoint: Path) -> dict[str, str]:
    """The planner service's rule settings that the agent was trained with (its run.json), where
    they are not the defaults: the rule and noisy-rule rows, and the LLM's rule fallback, must
    plan as the agent's training planner did."""
    settings = json.loads((Path(checkpoint) / "run.json").read_text())["settings"]
    env = {}
    if settings.get("door_subgoals", "goal") != "goal":
        env["LGRL_PLANNER_RULE_DOOR_SUBGOALS"] = settings["door_subgoals"]
    if settings.get("approach_subgoals"):
        env["LGRL_PLANNER_RULE_APPROACH_SUBGOALS"] = "true"
    return env


def agent_name(checkpoint: str | Path) -> str:
    """A published agent's name with its experiment (results/agents/keycorridor-fine/lgrl-s1:
    keycorridor-fine-lgrl-s1), since each experiment has its own lgrl-s1; else the run's folder name."""
    path = Path(checkpoint)
    return f"{path.parent.name}-{path.name}" if path.parent.parent.name == "agents" else path.name


def agent_units(args: argparse.Namespace, llm_url: str | None) -> list[Unit]:
    name = agent_name(args.checkpoint)
    rules = checkpoint_rule_env(args.checkpoint)
    units = []
    for env_id in args.envs:
        for backend in ("rule", "noisy-rule", args.llm_backend):
            env = Cell(args.mode, args.prompt).planner_env(llm_url, fallback=True) if backend == "local" else {}
            if backend in ("deepseek", "openai"):
                env = {"LGRL_PLANNER_STRUCTURED_OUTPUT": args.mode}
            env = {**env, **rules}
            view = "" if args.observability == "partial" else f"__{args.observability}"  # partial: the first tables' names
            units.append(Unit(
                out=args.out / "agents" / f"{name}__{backend}__{env_id}{view}.json", env_id=env_id, episodes=args.episodes,
                seed=args.seed, backend=backend, planner_env=env, checkpoint=str(args.checkpoint), observability=args.observability,
                labels={"checkpoint": str(args.checkpoint), "planner": backend, "fallback": backend not in ("rule", "noisy-rule"),
                        "view": args.observability},
                chunk_episodes=args.chunk_episodes,
            ))
    return units


def run_agents(args: argparse.Namespace) -> int:
    with contextlib.ExitStack() as stack:
        url = stack.enter_context(llm_endpoint(args.llm_url, args.work, args.model, args.threads)) if args.llm_backend == "local" else None
        for unit in agent_units(args, url):
            unit.run(args.work / "agents")
    write_agents_table(args.out)
    return 0


def write_agents_table(out: Path) -> None:
    rows = [r for p in sorted((out / "agents").glob("*.json")) if (r := read_json(p))]
    lines = ["| agent | env | view | planner | episodes | success | avg steps | decisions by the planner's model |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        share = _pct(r["model_share"]) if r["fallback"] else "-"
        lines.append(f"| {agent_name(r['checkpoint'])} | {r['env']} | {r.get('view', 'partial')} | {r['planner']} | {r['episodes']} "
                     f"| {r['success_rate']:.3f} | {r['avg_steps']:.2f} | {share} |")
    (out / "agents.md").write_text("\n".join(lines) + "\n")
    (out / "agents.json").write_text(json.dumps({"rows": rows}, indent=2) + "\n")


# --- command line -------------------------------------------------------------------------------


def _names(value: str) -> list[str]:
    return [v.strip() for v in value.split(",") if v.strip()]


def _envs(value: str) -> list[str]:
    from lgrl_trainer.rl.config import resolve_env_id

    return [resolve_env_id(v) for v in _names(value)]


def _positive(value: str) -> int:
    n = int(value)
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {n}")
    return n


def _chunks(p: argparse.ArgumentParser) -> None:
    p.add_argument("--chunk-episodes", type=_positive, default=CHUNK_EPISODES,
                   help=f"episodes per resumable chunk (default {CHUNK_EPISODES}): a run cut off keeps its finished chunks, "
                        "so a cell whose episodes take minutes each is better run in small ones; the chunk size is part of "
                        "each chunk's file name, so a finished unit is read back only with the size it ran with")


def _common(p: argparse.ArgumentParser, envs: Sequence[str], episodes: int) -> None:
    p.add_argument("--envs", type=_envs, default=list(envs), help="envs (ids or short names), comma-separated")
    p.add_argument("--episodes", type=int, default=episodes)
    p.add_argument("--seed", type=int, default=0, help="first seed")
    p.add_argument("--out", type=Path, default=Path("results/llm"), help="results (JSON, tables)")
    p.add_argument("--work", type=Path, default=Path("runs/llm"), help="planner data dirs, the server's log")
    p.add_argument("--llm-url", default=None, help="an OpenAI-compatible server already running (default: start ours)")
    p.add_argument("--model", default="smollm2-135m-instruct", help="the local server's model")
    p.add_argument("--threads", type=_positive, default=None,
                   help="CPU threads of the server started here (default min(2, cores)); ignored with --llm-url")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m lgrl_trainer.llm_eval", description=__doc__.split("\n")[0])
    parser.add_argument("--log-level", default="INFO")
    sub = parser.add_subparsers(dest="command", required=True)
    m = sub.add_parser("measure", help="the model alone, fallback off, per mode and prompt (scripted executor)")
    _common(m, DEMO_ENVS, 200)
    m.add_argument("--modes", type=_names, default=list(MODES))
    m.add_argument("--prompts", type=_names, default=list(PROMPTS))
    m.add_argument("--full-cell", type=_names, default=["json_schema", "compact"], help="MODE,PROMPT run with --episodes")
    m.add_argument("--other-episodes", type=int, default=200, help="episodes of every other cell")
    _chunks(m)
    m.set_defaults(_run=run_measure)
    p = sub.add_parser("prompts", help="each prompt (and mode) on the same decisions")
    _common(p, DEMO_ENVS, 10)
    p.add_argument("--modes", type=_names, default=["json_schema", "off"])
    p.add_argument("--prompts", type=_names, default=list(PROMPTS))
    p.set_defaults(_run=run_prompts)
    a = sub.add_parser("agents", help="a trained agent with rule, noisy-rule and LLM subgoals")
    _common(a, AGENT_ENVS, 100)
    a.add_argument("--checkpoint", type=Path, required=True, metavar="RUN_DIR")
    _chunks(a)
    a.add_argument("--llm-backend", default="local", choices=("local", "deepseek", "openai", "openai-compatible"))
    a.add_argument("--mode", default="auto", help="structured output of the LLM row (auto: json_schema for local, JSON mode for deepseek)")
    a.add_argument("--prompt", default="compact", choices=tuple(PROMPTS), help="prompt of the local LLM row")
    a.add_argument("--observability", choices=("partial", "full"), default="partial",
                   help="what every row's planner sees: the world as the agent has seen it (default), or all of it, as the "
                        "rule planner that trained the published agents did (--subgoals full)")
    a.set_defaults(_run=run_agents)
    t = sub.add_parser("tables", help="write the tables again from the JSONs under --out")
    t.add_argument("--out", type=Path, default=Path("results/llm"))
    t.set_defaults(_run=run_tables)
    return parser


def run_tables(args: argparse.Namespace) -> int:
    """Every table again from the unit JSONs under --out (after a run was cut off)."""
    write_measure_table(args.out)
    if (args.out / "prompts").is_dir():
        write_prompts_table(args.out / "prompts")
    if (args.out / "agents").is_dir():
        write_agents_table(args.out)
    return 0


TABLE_MARK = re.compile(r"^<!-- table: (?P<file>[\w./-]+) -->$")


def embed_tables(readme: Path) -> None:
    """Copy each table file into `readme` below the `<!-- table: FILE -->` lines that name it
    (FILE relative to the readme's folder), in place of the table there, so that the prose's
    copy is always the one the JSONs make."""
    if not readme.exists():
        return
    lines = readme.read_text().splitlines()
    out: list[str] = []
    i = 0
    while i < len(lines):
        line = lines[i]
        out.append(line)
        i += 1
        mark = TABLE_MARK.match(line)
        if mark is None:
            continue
        table = readme.parent / mark["file"]
        if not table.exists():
            raise FileNotFoundError(f"{readme}: '{line}' names {table}, which does not exist")
        out.extend(table.read_text().splitlines())
        while i < len(lines) and lines[i].startswith("|"):  # the old copy's rows
            i += 1
    readme.write_text("\n".join(out) + "\n")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    checkpoint = getattr(args, "checkpoint", None)
    if checkpoint is not None and not (checkpoint / "checkpoint.pt").exists():  # before any server starts
        parser.error(f"--checkpoint {checkpoint}: not a trained run directory (no checkpoint.pt)")
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    # the `with` blocks then stop the llama.cpp server (in a session of its own, which no signal to
    # this process reaches), the planner and the evaluation in flight; a chunk cut off runs again
    unwind_on_sigterm("stopping the servers and the evaluation this run started; rerun the same command to go on")
    rc = int(args._run(args) or 0)
    embed_tables(args.out / "README.md")
    return rc


if __name__ == "__main__":
    sys.exit(main())
