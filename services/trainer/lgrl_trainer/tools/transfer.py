"""The KeyCorridor experiment under our tuned protocol, for agents that transfer.

    python -m lgrl_trainer.experiments transfer [--protocol tuned|fine|teachers|larger|mixed|mixed-3m|mixed-goto8x8|mixed-goto8x8-rec16|mixed-goto8x8-rec16-3m|s3r3-weighted|s3r3-weighted-2m|paper] [--methods ...] [--jobs 2]   # resumable
    python -m lgrl_trainer.experiments transfer --publish-only               # tables from what is there
    python -m lgrl_trainer.experiments transfer --check                      # re-evaluate the published agents

The paper-protocol rows (`experiments keycorridor`) stay as they are. This protocol changes what
results/keycorridor/diagnosis.md found to hold the agents back, and nothing else:

- lr 1e-3 (the paper's 1e-4 took millions of frames to ground the text);
- FiLM text fusion (`--text-fusion film`): with the paper's concatenation at the heads, base
  stayed near 0.2 on GoToDoor-5x5 after 300k frames; with FiLM it passed 0.9 by 200k;
- an entropy coefficient of 0.001 on the GoTo stages' samples (`--entropy-coef-env`), 0.01 on
  the others: with 0.01 a random `done` or `toggle` caps GoToObject near 0.85, with 0.001
  everywhere KeyCorridorS3R1's closed doors are never tried;
- rehearsal (`--curriculum-rehearsal 0.25`): a quarter of the slots keep playing the stages
  already left, so the GoTo stages' `done` is not forgotten on the KeyCorridor stages;
- the paper's curriculum as it is: S4R3 and S5R3 after S3R3 were tried, learned nothing in 1M
  frames on S4R3 and took S3R3 from 0.94 down to 0.35 and 0.09 (results/keycorridor/diagnosis.md);
- the split text layout (the trainer's default) and a 1M-frame stage budget.

The `fine` protocol is the tuned one with finer rule plans and rehearsal that waits, as the
diagnosis's last sections argue. The rule planner names every closed door on the way as a subgoal
(`--door-subgoals all`), so KeyCorridorS3R1's key-room door is paid for instead of found by
chance. It also puts "go to X" before each "pick up X" (`--approach-subgoals`): the walk is the
GoTo stages' skill, and UnlockPickup's failures were walks to its key and box. The planner
service of its runs and evaluations is started with the same options
(LGRL_PLANNER_RULE_DOOR_SUBGOALS=all, LGRL_PLANNER_RULE_APPROACH_SUBGOALS=true). The rehearsal
slots go to the stages that slip (`--curriculum-rehearsal-weighting deficit`), which without door
subgoals stalled S3R1. Even with it, the GoTo stages' rehearsal can keep `toggle`
from ever being tried on S3R1 (a GoTo episode ends on `toggle` with nothing: the second seed of
the door diagnostic never toggled in 1.2M frames of S3R1), so rehearsal starts on a stage only
once it pays (`--curriculum-rehearsal-after 0.5`). It also trains S3R3 on to 0.99 rolling success
(`--curriculum-final-threshold 0.99`, the target) instead of stopping at 0.95. Its agents are under `results/agents/keycorridor-fine/`
and its tables under `results/keycorridor/fine/`.

The `teachers` protocol is the fine one with stage teachers (`--curriculum-distill 1.0`): each
stage's policy, frozen when the stage is left, pulls the policy back towards itself on that
stage's rehearsal frames. A stage lost meanwhile came back under it, where further PPO training
on all stages did not bring it back (diagnosis.md, "Consolidation" and "Stage teachers"). Agents
under `results/agents/keycorridor-teachers/`, tables under `results/keycorridor/teachers/`.

The `larger` protocol is the teachers one on the paper's curriculum to its end ("S3R3 ->
larger": S4R3, S5R3 and S6R3 after S3R3), whose rooms grow to UnlockPickup's size. It trains
for 6M frames at gamma 0.97, with the GoTo stages' entropy bonus of 0.001 on every stage (with
0.01 the policy came apart on S4R3, which pays little, and on the KeyCorridor stages it kept the
toggles that remove UnlockPickup's box; door subgoals now pay S3R1's first toggles, which 0.001
once kept from being tried). Its rehearsal slots carry the
teachers' KL while rehearsal is closed (`--curriculum-rehearsal-closed distill`), and rehearsal
opens after at most 300k frames on a stage (`--curriculum-rehearsal-after-frames 300000`): the
larger stages never pay the 0.5 that opens it otherwise. Each of these came out of a diagnostic
run (diagnosis.md, "The larger KeyCorridors again", "Rehearsal that opens on the larger
stages" and "Entropy 0.001 on every stage").

The `mixed` protocol starts each run from the published `larger` agent of its method and seed
and trains it 1M frames more with all eight stages at once (the paper's mixed-task training; even
slots, a fresh optimizer at lr 3e-4, no curriculum, rehearsal or teachers). Every successful
episode got shorter in its diagnosis runs (diagnosis.md, "A last phase with every stage at once").
`mixed-3m` is the same phase for 3M frames (agents under `results/agents/keycorridor-mixed-3m/`).
`mixed-goto8x8` is the 1M-frame phase with GoToObject's 8x8 room in place of the 6x6 one
(agents under `results/agents/keycorridor-mixed-goto8x8/`); `mixed-goto8x8-rec16` is that phase
with the LSTM trained through 16 steps (`--recurrence 16`), and `mixed-goto8x8-rec16-3m` the same
for 3M frames. `s3r3-weighted` trains the `mixed-goto8x8-rec16-3m` agents 1M frames more with
three tenths of the slots on S3R3 (`--env-weights`; agents under
`results/agents/keycorridor-s3r3-weighted/`), and `s3r3-weighted-2m` trains those 1M frames more
with the same weights (`results/agents/keycorridor-s3r3-weighted-2m/`).

The `paper` protocol is not ours: it is `experiments keycorridor`'s training (the paper's
hyperparameters) run again under this driver so that its agents are published beside the others,
under `results/agents/keycorridor-paper/`. The committed paper-protocol rows stay as they are;
its rows are a second run of the same protocol, one seed per method.

Zero-shot stays zero-shot: no BabyAI-GoToObj or UnlockPickup env is in the curriculum or its
rehearsal. Each run's directory is its published agent, `results/agents/keycorridor-tuned/
<method>-s<seed>/` (run.json, checkpoint.pt, log.csv): while a run trains, its checkpoint holds
the optimizer so that a later invocation resumes it; once done, the checkpoint is rewritten
without it (model, vocabulary and counters: what `lgrl-trainer eval --checkpoint` reads).
Evaluations are the paper-protocol ones (1000 episodes, seeds 0-999, rule and noisy-rule 0.2,
retention on GoToDoor and GoToObject), run with `eval --batch 32`, whose draws do not depend on
the batch size, so `--check` re-makes every figure exactly.
"""

from __future__ import annotations

import json
import logging
import math
import os
import subprocess
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import torch

from lgrl_trainer.rl.config import GOTO_OBJECT_8X8, METHODS, resolve_env_id
from lgrl_trainer.tools.evaluate import wilson_interval
from lgrl_trainer.tools.experiments.settings import (
    EXPERIMENT_TEXT_LAYOUT,
    KEYCORRIDOR_CURRICULUM,
    KEYCORRIDOR_FRAMES,
    KEYCORRIDOR_STAGE_FRAMES,
)

log = logging.getLogger(__name__)

STAGES = ("GoToDoor", "GoToObject", "KeyCorridorS3R1", "KeyCorridorS3R2", "KeyCorridorS3R3")
TRAIN_ARGS = ("--lr", "1e-3", "--text-fusion", "film", "--entropy-coef-env", "GoToDoor=0.001,GoToObject=0.001",
              "--curriculum-rehearsal", "0.25", "--text-layout", "split", "--curriculum-stage-frames", "1000000",
              "--no-tensorboard")


@dataclass(frozen=True)
class Protocol:
    """One training protocol of the experiment: its runs' flags, the planner settings its runs and
    evaluations need, and where its agents and tables go."""

    name: str  # --protocol; results/keycorridor/<name>/
    experiment: str  # results/agents/<experiment>/<method>-s<seed>/
    label: str  # the table's protocol column
    train_args: tuple[str, ...]
    planner_env: tuple[tuple[str, str], ...] = ()  # the planner service's settings (env variables)
    stages: tuple[str, ...] = STAGES  # the curriculum
    frames: int | None = None  # each run's frame budget (None: the experiment's --frames)
    init_from: str | None = None
    """an experiment whose published agent of the same method and seed each run starts from, with
    every stage played at once (even slots, `train --env`) instead of one after another"""
    seeds: tuple[tuple[str, tuple[int, ...]], ...] = ()  # per method, where not SEEDS'

    def stage_args(self, agents_root: Path, agent: Agent, threshold: float) -> list[str]:
        """The trainer flags that say what a run of `agent` plays (and starts from)."""
        if self.init_from is None:
            return ["--curriculum", ",".join(self.stages), "--curriculum-threshold", str(threshold)]
        return ["--env", ",".join(self.stages), "--init-from", str(agents_root / self.init_from / agent.name)]


TUNED = Protocol("tuned", "keycorridor-tuned", "ours (tuned)", TRAIN_ARGS)
FINE = Protocol("fine", "keycorridor-fine", "ours (tuned, finer subgoals)",
                (*TRAIN_ARGS, "--curriculum-rehearsal-weighting", "deficit", "--curriculum-rehearsal-after", "0.5",
                 "--door-subgoals", "all", "--approach-subgoals", "--curriculum-final-threshold", "0.99"),
                (("LGRL_PLANNER_RULE_DOOR_SUBGOALS", "all"), ("LGRL_PLANNER_RULE_APPROACH_SUBGOALS", "true")))
TEACHERS = Protocol("teachers", "keycorridor-teachers", "ours (finer subgoals, stage teachers)",
                    (*FINE.train_args, "--curriculum-distill", "1.0"), FINE.planner_env)
LARGER_STAGES = ("KeyCorridorS4R3", "KeyCorridorS5R3", "KeyCorridorS6R3")
LARGER = Protocol(
    "larger", "keycorridor-larger", "ours (stage teachers, S4R3-S6R3 after S3R3)",
    (*TEACHERS.train_args, "--entropy-coef", "0.001", "--gamma", "0.97", "--curriculum-rehearsal-closed", "distill",
     "--curriculum-rehearsal-after-frames", "300000"),
    TEACHERS.planner_env, stages=(*STAGES, *LARGER_STAGES), frames=6_000_000)
# The larger protocol's agents, trained on for 1M frames with all eight stages at once (the paper's
# mixed-task training) at a lower lr: a fresh optimizer, no curriculum, no teachers. The model and
# planner flags are the larger protocol's; so are its entropy and discount.
MIXED = Protocol(
    "mixed", "keycorridor-mixed", "ours (larger, then mixed-task)",
    ("--text-fusion", "film", "--text-layout", "split", "--door-subgoals", "all", "--approach-subgoals", "--lr", "3e-4",
     "--entropy-coef", "0.001", "--gamma", "0.97", "--no-tensorboard"),
    LARGER.planner_env, stages=LARGER.stages, frames=1_000_000, init_from=LARGER.experiment)
# The same phase for 3M frames: in the diagnosis runs S3R3 and UnlockPickup were still gaining at 1M.
MIXED_3M = Protocol("mixed-3m", "keycorridor-mixed-3m", "ours (larger, then 3M frames mixed-task)", MIXED.train_args,
                    MIXED.planner_env, stages=MIXED.stages, frames=3_000_000, init_from=MIXED.init_from)
# The mixed phase with GoToObject's other registered room, 8x8 with two objects, where the
# curriculum played 6x6: the mixed agents fail on walks of several cells to an object not close by,
# which a 6x6 room never asks for (diagnosis.md, "Where the mixed agents still fail"). The same
# Minigrid env; no zero-shot family. The retention rows stay on the curriculum's 6x6 room.
MIXED_GOTO8X8 = Protocol("mixed-goto8x8", "keycorridor-mixed-goto8x8", "ours (larger, then mixed-task, GoToObject 8x8)",
                         MIXED.train_args, MIXED.planner_env,
                         stages=tuple(GOTO_OBJECT_8X8 if s == "GoToObject" else s for s in MIXED.stages),
                         frames=MIXED.frames, init_from=MIXED.init_from)
# mixed-goto8x8 with the LSTM trained through 16 steps of memory, not 4: its agents' failures
# are loops of one action hundreds of steps long (diagnosis.md, "Memory through 16 steps").
MIXED_GOTO8X8_REC16 = Protocol("mixed-goto8x8-rec16", "keycorridor-mixed-goto8x8-rec16",
                               "ours (larger, then mixed-task, GoToObject 8x8, recurrence 16)",
                               (*MIXED.train_args, "--recurrence", "16"), MIXED.planner_env,
                               stages=MIXED_GOTO8X8.stages, frames=MIXED.frames, init_from=MIXED.init_from)
# The same phase for 3M frames: at recurrence 16 the longer phase kept GoToObj, which recurrence 4
# had lost on one seed, and won S3R3 and GoToObject (6x6) (diagnosis.md, "Memory through 16 steps").
MIXED_GOTO8X8_REC16_3M = Protocol("mixed-goto8x8-rec16-3m", "keycorridor-mixed-goto8x8-rec16-3m",
                                  "ours (larger, then 3M frames mixed-task, GoToObject 8x8, recurrence 16)",
                                  MIXED_GOTO8X8_REC16.train_args, MIXED.planner_env, stages=MIXED_GOTO8X8.stages,
                                  frames=MIXED_3M.frames, init_from=MIXED.init_from)
# The mixed-goto8x8-rec16-3m agents trained 1M frames more with three tenths of the slots on S3R3
# and a tenth on each other stage (`--env-weights`): in the even phase S3R3 has an eighth, and its
# target is the one the five-stage runs reach and the eight-stage ones miss (diagnosis.md, "S3R3
# weighted up"). A fresh optimizer at the phase's lr, as every mixed phase.
S3R3_WEIGHTED_STAGES = MIXED_GOTO8X8.stages
S3R3_WEIGHTS = ",".join("3" if stage == "KeyCorridorS3R3" else "1" for stage in S3R3_WEIGHTED_STAGES)
S3R3_WEIGHTED = Protocol("s3r3-weighted", "keycorridor-s3r3-weighted",
                         "ours (mixed-goto8x8-rec16-3m, then 1M frames with S3R3 weighted)",
                         (*MIXED_GOTO8X8_REC16.train_args, "--env-weights", S3R3_WEIGHTS), MIXED.planner_env,
                         stages=S3R3_WEIGHTED_STAGES, frames=MIXED.frames, init_from=MIXED_GOTO8X8_REC16_3M.experiment)
# The s3r3-weighted agents trained 1M frames more with the same weights (a fresh optimizer again):
# in its first 1M frames S3R3 rose from 0.936 to 0.972 (1000 episodes, mean of 3), still short
# of 0.99, the other envs level or better.
S3R3_WEIGHTED_2M = Protocol("s3r3-weighted-2m", "keycorridor-s3r3-weighted-2m",
                            "ours (s3r3-weighted, then 1M frames more with S3R3 weighted)", S3R3_WEIGHTED.train_args,
                            MIXED.planner_env, stages=S3R3_WEIGHTED_STAGES, frames=MIXED.frames,
                            init_from=S3R3_WEIGHTED.experiment)
# The paper's hyperparameters (`experiments keycorridor`: the trainer's defaults, the joint text
# layout, 2M frames per stage, no rehearsal, 10M frames) trained again so that its agents are
# published: the committed paper-protocol rows' weights were never kept. One seed per method, as
# those rows have.
PAPER = Protocol("paper", "keycorridor-paper", "ours (paper's hyperparameters, published agents)",
                 ("--text-layout", EXPERIMENT_TEXT_LAYOUT, "--curriculum-stage-frames", str(KEYCORRIDOR_STAGE_FRAMES),
                  "--no-tensorboard"),
                 stages=KEYCORRIDOR_CURRICULUM, frames=KEYCORRIDOR_FRAMES, seeds=(("lgrl", (1,)),))
PROTOCOLS: dict[str, Protocol] = {p.name: p for p in (TUNED, FINE, TEACHERS, LARGER, MIXED, MIXED_3M, MIXED_GOTO8X8,
                                                      MIXED_GOTO8X8_REC16, MIXED_GOTO8X8_REC16_3M, S3R3_WEIGHTED,
                                                      S3R3_WEIGHTED_2M, PAPER)}
EXPERIMENT, PROTOCOL = TUNED.experiment, TUNED.label  # the first protocol's, as its published files name them
SEEDS: dict[str, tuple[int, ...]] = {"lgrl": (1, 2, 3), "base": (1,), "reasoning-only": (1,), "no-guidance": (1,)}
EVAL_BATCH = 32
ZERO_SHOT_FAMILIES = ("BabyAI-GoToObj", "MiniGrid-UnlockPickup", "MiniGrid-BlockedUnlockPickup")
# The targets for the lgrl mean over seeds (rule subgoals): (min success, max avg steps).
TARGETS: dict[str, tuple[float, float]] = {
    "KeyCorridorS3R3": (0.99, 70.0), "GoToObj": (0.99, 6.0), "UnlockPickup": (0.90, 35.0),
    "GoToDoor": (0.95, math.inf), "GoToObject": (0.95, math.inf),
}


def check_zero_shot(stages: tuple[str, ...] = STAGES) -> None:
    """No stage (nor, with rehearsal, any env played) is of a zero-shot evaluation's family."""
    for stage in stages:
        env = resolve_env_id(stage)
        if env.startswith(ZERO_SHOT_FAMILIES):
            raise ValueError(f"curriculum stage {env} is of a zero-shot evaluation family {ZERO_SHOT_FAMILIES}")


@dataclass(frozen=True)
class Agent:
    method: str
    seed: int

    @property
    def name(self) -> str:
        return f"{self.method}-s{self.seed}"


def agents(methods: list[str], protocol: Protocol = TUNED) -> list[Agent]:
    """lgrl's seeds first, then one seed of each other method (the order runs are trained in);
    `protocol`'s seeds where it names its own."""
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"unknown method(s) {unknown}; choose from {', '.join(METHODS)}")
    seeds = SEEDS | dict(protocol.seeds)
    return [Agent(m, s) for m in sorted(methods, key=lambda m: m != "lgrl") for s in seeds[m]]


def slim_checkpoint(run_dir: Path) -> bool:
    """Rewrite a finished run's checkpoint without the optimizer, RNG state and stage teachers (a
    third of the size or less, no resume); True when it changed."""
    path = run_dir / "checkpoint.pt"
    payload = torch.load(path, map_location="cpu", weights_only=False)
    if "optimizer" not in payload:
        return False
    slim = {k: v for k, v in payload.items() if k not in ("optimizer", "rng")}
    slim["extra"] = {k: v for k, v in payload.get("extra", {}).items() if k not in ("ppo_generator", "teachers")}
    tmp = path.with_name(".checkpoint.pt.slim")
    torch.save(slim, tmp)
    tmp.replace(path)
    return True


# --- the table ----------------------------------------------------------------------------------


def summarize_seeds(cells: list[dict]) -> dict:
    """Mean, min and max over seeds of success and steps, and the Wilson interval of all their
    episodes pooled."""
    succ = [c["success_rate"] for c in cells]
    steps = [c["avg_steps"] for c in cells]
    episodes = sum(c["episodes"] for c in cells)
    wins = round(sum(c["success_rate"] * c["episodes"] for c in cells))
    lo, hi = wilson_interval(wins, episodes)
    return {"seeds": [c["seed"] for c in cells], "success_mean": sum(succ) / len(succ), "success_min": min(succ),
            "success_max": max(succ), "steps_mean": sum(steps) / len(steps), "steps_min": min(steps),
            "steps_max": max(steps), "pooled_ci95": [round(lo, 4), round(hi, 4)], "episodes": episodes}


def read_cells(eval_dir: Path) -> dict[tuple[str, str, str], list[dict]]:
    """(method, env short name, backend) -> the per-seed evaluation JSONs, seed order."""
    cells: dict[tuple[str, str, str], list[dict]] = {}
    for path in sorted(eval_dir.glob("*.json")):
        agent, env, backend = path.stem.split("_")
        method, seed = agent.rsplit("-s", 1)
        data = json.loads(path.read_text()) | {"seed": int(seed)}
        cells.setdefault((method, env, backend), []).append(data)
    return cells


def tuned_table(eval_dir: Path, paper_rows: list[dict], protocol: Protocol = TUNED) -> dict:
    """table.json's content: per cell the seeds' figures and their summary; the paper's and the
    paper-protocol figures beside them; the lgrl targets met or not."""
    cells = read_cells(eval_dir)
    rows = [{"method": m, "env": e, "backend": b, "per_seed": [
        {"seed": c["seed"], "success_rate": c["success_rate"], "avg_steps": c["avg_steps"], "ci95": c.get("ci95")}
        for c in cs], **summarize_seeds(cs)} for (m, e, b), cs in sorted(cells.items())]
    targets = []
    for env, (min_success, max_steps) in TARGETS.items():
        row = next((r for r in rows if (r["method"], r["env"], r["backend"]) == ("lgrl", env, "rule")), None)
        met = None if row is None else row["success_mean"] >= min_success and row["steps_mean"] <= max_steps
        targets.append({"env": env, "min_success": min_success, "max_avg_steps": None if math.isinf(max_steps) else max_steps,
                        "lgrl_success_mean": row and row["success_mean"], "lgrl_steps_mean": row and row["steps_mean"],
                        "met": met})
    return {"protocol": protocol.label, "stages": list(protocol.stages), "init_from": protocol.init_from,
            "train_args": list(protocol.train_args),
            "planner_env": dict(protocol.planner_env), "rows": rows, "targets": targets, "paper_protocol": paper_rows}


def _cell(row: dict | None) -> str:
    if row is None:
        return "-"
    text = f"{row['success_mean']:.3f} / {row['steps_mean']:.2f}"
    if len(row["seeds"]) > 1:
        text += f" ({row['success_min']:.3f}-{row['success_max']:.3f}, CI {row['pooled_ci95'][0]:.3f}-{row['pooled_ci95'][1]:.3f})"
    return text


def _single(row: dict | None) -> str:
    return "-" if row is None else f"{row['success_rate']:.3f} / {row['avg_steps']:.2f}"


def _what_it_plays(table: dict) -> str:
    if table.get("init_from"):
        args = table.get("train_args", [])
        slots = (f"slots weighted {args[args.index('--env-weights') + 1]}" if "--env-weights" in args else "even slots")
        return f"the `{table['init_from']}` agents trained on with {', '.join(table['stages'])} played at once ({slots})"
    return f"curriculum {' -> '.join(table['stages'])}"


def tuned_markdown(table: dict, paper: dict[str, dict[str, tuple[float, float]]], others: Sequence[dict] = ()) -> str:
    """table.md: `table`'s protocol against the paper, the paper's protocol and the `others`
    protocols' tables (their rows beside this one's)."""
    # The paper protocol's published agents sit next to its committed rows, before our protocols.
    protocols = sorted([*others, table], key=lambda t: t["protocol"] != PAPER.label)
    by = [(t["protocol"], {(r["method"], r["env"], r["backend"]): r for r in t["rows"]}) for t in protocols]
    old = {(r["method"], r["env"], r["backend"]): r for r in table["paper_protocol"]}
    envs = ("KeyCorridorS3R3", "GoToObj", "UnlockPickup")
    label = table["protocol"]
    planner = " ".join(f"{k}={v}" for k, v in table.get("planner_env", {}).items())
    lines = [f"# KeyCorridor, {label} against the paper and the paper's protocol", "",
             "Success rate / average steps over 1000 episodes (seeds 0-999), rule subgoals unless said. "
             f"{label}: {_what_it_plays(table)}, `{' '.join(table['train_args'])}`"
             + (f", planner `{planner}`" if planner else "") + "; lgrl is the mean over its seeds (min-max over seeds, "
             "Wilson 95% interval of the pooled episodes).", "",
             "| method | protocol | " + " | ".join(envs) + " | S3R3 noisy-rule 0.2 |", "|---|---|" + "---|" * (len(envs) + 1)]
    for method in METHODS:
        lines.append(f"| {method} | paper | " + " | ".join(f"{paper[e][method][0]:.3f} / {paper[e][method][1]:.2f}" for e in envs) + " | - |")
        p = [old.get((method, e, "rule")) for e in envs] + [old.get((method, "KeyCorridorS3R3", "noisy-rule"))]
        lines.append(f"| {method} | ours (paper's hyperparameters) | " + " | ".join(_single(c) for c in p) + " |")
        for name, cells in by:
            t = [cells.get((method, e, "rule")) for e in envs] + [cells.get((method, "KeyCorridorS3R3", "noisy-rule"))]
            lines.append(f"| {method} | {name} | " + " | ".join(_cell(c) for c in t) + " |")
    lines += ["", "Retention: the first two stages evaluated after the whole curriculum (rule subgoals):", "",
              "| method | protocol | GoToDoor | GoToObject |", "|---|---|---|---|"]
    for method in METHODS:
        p = [old.get((method, e, "rule")) for e in ("GoToDoor", "GoToObject")]
        lines.append(f"| {method} | ours (paper's hyperparameters) | " + " | ".join(_single(c) for c in p) + " |")
        for name, cells in by:
            lines.append(f"| {method} | {name} | " + " | ".join(_cell(cells.get((method, e, "rule"))) for e in ("GoToDoor", "GoToObject")) + " |")
    lines += ["", f"lgrl targets (mean over seeds, rule subgoals), {label}:", "", "| env | target | lgrl | met |", "|---|---|---|---|"]
    for t in table["targets"]:
        target = f">= {t['min_success']:.2f}" + (f" / <= {t['max_avg_steps']:g}" if t["max_avg_steps"] else "")
        got = "-" if t["lgrl_success_mean"] is None else f"{t['lgrl_success_mean']:.3f} / {t['lgrl_steps_mean']:.2f}"
        lines.append(f"| {t['env']} | {target} | {got} | {'-' if t['met'] is None else 'yes' if t['met'] else 'no'} |")
    return "\n".join(lines) + "\n"


# --- re-evaluation of the published agents (make table) ----------------------------------------


def check_published(paths: list[Path], trainer_cmd: list[str], planner_url: str, tolerance: float = 0.0,
                    jobs: int | None = None) -> list[str]:
    """Re-evaluate each committed evaluation JSON's agent with the same env, backend, seeds and
    batch, `jobs` at a time (default: one per core); the differences found (empty: every figure
    re-made). Each line is printed as its evaluation ends, in the order given."""
    with ThreadPoolExecutor(max_workers=jobs or os.cpu_count() or 1) as pool:
        results = [pool.submit(_recheck, path, trainer_cmd, planner_url, tolerance) for path in paths]
        problems = []
        for future in results:
            line, found = future.result()
            print(line, flush=True)
            problems += found
    return problems


def _recheck(path: Path, trainer_cmd: list[str], planner_url: str, tolerance: float) -> tuple[str, list[str]]:
    want = json.loads(path.read_text())
    if missing := [k for k in ("checkpoint", "env", "episodes", "seed", "backend", "batch") if k not in want]:
        return f"{path.name}: not checkable", [f"{path.name}: records no {', '.join(missing)}, so it cannot be re-made"]
    out = path.with_name(f".check-{path.name}")
    argv = [*trainer_cmd, "eval", "--checkpoint", want["checkpoint"], "--env", want["env"], "--episodes",
            str(want["episodes"]), "--seed", str(want["seed"]), "--planner-url", planner_url,
            "--backend", want["backend"], "--batch", str(want["batch"]), "--json", str(out)]
    code = subprocess.call(argv, stdout=subprocess.DEVNULL)
    if code != 0:
        return f"{path.name}: eval exited {code}", [f"{path.name}: eval exited {code}"]
    got = json.loads(out.read_text())
    out.unlink()
    problems = [f"{path.name}: {key} {got[key]} against the committed {want[key]}"
                for key in ("success_rate", "avg_steps") if abs(got[key] - want[key]) > tolerance]
    return f"{path.name}: {got['success_rate']:.3f} / {got['avg_steps']:.2f}", problems
