"""Short diagnostic runs for the transfer problem (results/keycorridor/diagnosis.md).

    python -m lgrl_trainer.diagnosis run [--only NAME,...] [--jobs 2]   # train + evaluate, resumable
    python -m lgrl_trainer.diagnosis table                             # rewrite the summary only
    python -m lgrl_trainer.diagnosis list                              # the runs and their commands

Each diagnostic is a few hundred thousand frames on one question (learning rate, rehearsal,
entropy, the GoToObject stage, the text path), 2 seeds, subgoals from the in-process rule planner
(the same answers as the service's `rule` backend). After training, each run is evaluated on the
envs its question needs (`eval --batch`, seeds 0.., rule subgoals). A rerun skips finished
trainings and evaluations and resumes unfinished ones. Runs live under runs/diagnosis/ (not
committed); the summary goes to results/keycorridor/diagnosis.{json,md-table}.

SIGTERM or Ctrl-C stops `run` and the trainings and evaluations it started: each gets one SIGTERM
(a trainer saves its checkpoint and exits), and no new one starts. The next `run` resumes them.
"""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from lgrl_trainer.rl.config import ENV_ALIASES, GOTO_OBJECT_8X8
from lgrl_trainer.runs.run_log import read_rows
from lgrl_trainer.tools.experiments.convergence import frames_to_success
from lgrl_trainer.tools.stopping import unwind_on_sigterm

RUNS = Path("runs/diagnosis")
RESULTS = Path("results/keycorridor")
EVAL_EPISODES = 200
EVAL_BATCH = 32
SEEDS = (1, 2)
CURRICULUM_3 = "GoToDoor,GoToObject,KeyCorridorS3R1"
ENTROPY_GOTO = "GoToDoor=0.001,GoToObject=0.001"
CURRICULUM_2 = "GoToDoor,GoToObject"
CURRICULUM_2_EVALS = ("GoToDoor", "GoToObject", "GoToObj")
CURRICULUM_5 = "GoToDoor,GoToObject,KeyCorridorS3R1,KeyCorridorS3R2,KeyCorridorS3R3"
CURRICULUM_5_EVALS = ("GoToDoor", "GoToObject", "KeyCorridorS3R3", "GoToObj", "UnlockPickup")
# The paper's curriculum goes on past S3R3 to larger KeyCorridors ("-> larger"); S6R3's rooms are
# 4x4 inside, as UnlockPickup's are (S3R3's are one cell).
CURRICULUM_8 = f"{CURRICULUM_5},KeyCorridorS4R3,KeyCorridorS5R3,KeyCorridorS6R3"
CURRICULUM_8_EVALS = (*CURRICULUM_5_EVALS, "KeyCorridorS6R3")
CURRICULUM_8_GOTO8X8 = CURRICULUM_8.replace("GoToObject", GOTO_OBJECT_8X8)
CURRICULUM_8_GOTO8X8_EVALS = (*CURRICULUM_8_EVALS, GOTO_OBJECT_8X8)
ENTROPY_LARGER = "KeyCorridorS4R3=0.001,KeyCorridorS5R3=0.001,KeyCorridorS6R3=0.001"
# The tuned protocol's settings (lgrl_trainer.tools.transfer.TRAIN_ARGS), written out here so that
# a change there does not change what a finished diagnostic run was.
TUNED_ARGS = ("--lr", "1e-3", "--text-fusion", "film", "--entropy-coef-env", ENTROPY_GOTO, "--curriculum-rehearsal", "0.25",
              "--text-layout", "split", "--curriculum-stage-frames", "1000000")
FINE_AGENT = "results/agents/keycorridor-fine/lgrl-s{seed}"
LARGER_AGENT = "results/agents/keycorridor-larger/lgrl-s{seed}"
REC16_3M_AGENT = "results/agents/keycorridor-mixed-goto8x8-rec16-3m/lgrl-s{seed}"
CONSOLIDATE_ARGS = ("--method", "lgrl", "--text-fusion", "film", "--text-layout", "split", "--door-subgoals", "all",
                    "--approach-subgoals")
# The mixed phase with GoToObject's 8x8 room (polish8-goto8x8, the protocol mixed-goto8x8), from
# the larger agents; GOTO8X8_PHASE_ARGS is the phase from any agent.
GOTO8X8_PHASE_ARGS = ("--env", CURRICULUM_8_GOTO8X8, *CONSOLIDATE_ARGS, "--lr", "3e-4", "--entropy-coef", "0.001",
                      "--gamma", "0.97")
POLISH_GOTO8X8_ARGS = ("--init-from", LARGER_AGENT, *GOTO8X8_PHASE_ARGS)
# The fine protocol's settings (lgrl_trainer.tools.transfer.FINE), written out for the same reason.
FINE_ARGS = (*TUNED_ARGS, "--curriculum-rehearsal-weighting", "deficit", "--curriculum-rehearsal-after", "0.5",
             "--door-subgoals", "all", "--approach-subgoals", "--curriculum-final-threshold", "0.99")
CURRICULUM_EVALS = ("GoToDoor", "GoToObject", "KeyCorridorS3R1", "GoToObj", "UnlockPickup")


@dataclass(frozen=True)
class Diagnostic:
    name: str
    question: str
    args: tuple[str, ...]
    frames: int
    evals: tuple[str, ...] = ()
    seeds: tuple[int, ...] = SEEDS
    continues: str | None = None
    """the diagnostic whose finished run (same seed) this one trains on from: a copy of its run
    directory, resumed with `args` (only what a resume may change: the budget, the stop rules)."""


def _d(name: str, question: str, frames: int, *args: str, evals: tuple[str, ...] = (),
       seeds: tuple[int, ...] = SEEDS, continues: str | None = None) -> Diagnostic:
    return Diagnostic(name, question, tuple(args), frames, evals, seeds, continues)


# The GoToObject specialist of the entropy question (gotoobject-lgrl-film-ent0.001), the base of
# the runs that change one thing about how it learns to walk.
SPECIALIST_ARGS = ("--env", "GoToObject", "--method", "lgrl", "--lr", "1e-3", "--text-fusion", "film", "--entropy-coef", "0.001")


def _specialist(suffix: str, question: str, *change: str) -> Diagnostic:
    return _d(f"gotoobject-lgrl-film-ent0.001-{suffix}", question, 500_000, *SPECIALIST_ARGS, *change,
              evals=("GoToObject", "GoToObj"))


# The teachers diagnostic (curr5-fine-distill1, which became the teachers protocol), the base of
# the curriculum runs that change one thing.
def _teachers_args(curriculum: str, entropy: str = ENTROPY_GOTO) -> tuple[str, ...]:
    fine = list(FINE_ARGS)
    fine[fine.index("--entropy-coef-env") + 1] = entropy
    return ("--curriculum", curriculum, "--method", "lgrl", "--curriculum-threshold", "0.95", *fine,
            "--curriculum-distill", "1.0")


TEACHERS_ARGS = _teachers_args(CURRICULUM_5)


def _no_guidance(args: tuple[str, ...]) -> tuple[str, ...]:
    """`args` with `--method no-guidance` for lgrl (subgoals planned and paid, not shown)."""
    out = list(args)
    out[out.index("--method") + 1] = "no-guidance"
    return tuple(out)


def _teachers(suffix: str, question: str, *change: str) -> Diagnostic:
    return _d(f"curr5-fine-distill1-{suffix}", question, 4_000_000, *TEACHERS_ARGS, *change, evals=CURRICULUM_5_EVALS)


DIAGNOSTICS: tuple[Diagnostic, ...] = (
    # Learning rate: the paper's 1e-4 against rl-starter-files' 1e-3, on the first stage.
    _d("gotodoor-base-lr1e-4", "lr", 300_000, "--env", "GoToDoor", "--method", "base", "--lr", "1e-4"),
    _d("gotodoor-base-lr1e-3", "lr", 300_000, "--env", "GoToDoor", "--method", "base", "--lr", "1e-3"),
    # Text fusion: the paper's concatenation at the heads against FiLM in the ConvNet. GoToDoor
    # and GoToObject ask "which of the objects in view", a product of text and image.
    _d("gotodoor-base-lr1e-3-film", "fusion", 300_000, "--env", "GoToDoor", "--method", "base", "--lr", "1e-3",
       "--text-fusion", "film"),
    _d("gotoobject-lgrl-lr1e-3", "fusion", 300_000, "--env", "GoToObject", "--method", "lgrl", "--lr", "1e-3",
       evals=("GoToObject", "GoToObj")),
    _d("gotoobject-lgrl-lr1e-3-film", "fusion", 300_000, "--env", "GoToObject", "--method", "lgrl", "--lr", "1e-3",
       "--text-fusion", "film", evals=("GoToObject", "GoToObj")),
    # Forgetting: three stages with and without rehearsal, then the first two evaluated again.
    _d("curr3-lgrl-film-reh0", "rehearsal", 1_000_000, "--curriculum", CURRICULUM_3, "--method", "lgrl",
       "--lr", "1e-3", "--text-fusion", "film", "--curriculum-stage-frames", "300000",
       evals=CURRICULUM_EVALS),
    _d("curr3-lgrl-film-reh0.25", "rehearsal", 1_000_000, "--curriculum", CURRICULUM_3, "--method", "lgrl",
       "--lr", "1e-3", "--text-fusion", "film", "--curriculum-stage-frames", "300000", "--curriculum-rehearsal", "0.25",
       evals=CURRICULUM_EVALS),
    # The text path: GoToObject has two objects, so above 0.5 the policy reads which one.
    _d("gotoobject-base-lr1e-3-film", "text", 300_000, "--env", "GoToObject", "--method", "base", "--lr", "1e-3",
       "--text-fusion", "film", evals=("GoToObject", "GoToObj")),
    _d("curr3-lgrl-film-reh0.1", "rehearsal", 1_000_000, "--curriculum", CURRICULUM_3, "--method", "lgrl",
       "--lr", "1e-3", "--text-fusion", "film", "--curriculum-stage-frames", "300000", "--curriculum-rehearsal", "0.1",
       evals=CURRICULUM_EVALS),
    # Lower priority: the paper's lr on GoToObject, and a smaller entropy bonus.
    _d("gotoobject-lgrl-lr1e-4", "lr", 500_000, "--env", "GoToObject", "--method", "lgrl", "--lr", "1e-4",
       evals=("GoToObject", "GoToObj")),
    _d("gotoobject-lgrl-film-ent0.001", "entropy", 500_000, "--env", "GoToObject", "--method", "lgrl",
       "--lr", "1e-3", "--text-fusion", "film", "--entropy-coef", "0.001", evals=("GoToObject", "GoToObj")),
    # The entropy bonus of 0.01 keeps `done` and `toggle` (both end a GoTo episode) likely enough
    # to cap GoToObject near 0.85; the curriculum again with 0.001, at two rehearsal shares.
    _d("curr3-lgrl-film-ent0.001-reh0.1", "entropy", 1_000_000, "--curriculum", CURRICULUM_3, "--method", "lgrl",
       "--lr", "1e-3", "--text-fusion", "film", "--entropy-coef", "0.001", "--curriculum-stage-frames", "300000",
       "--curriculum-rehearsal", "0.1", evals=CURRICULUM_EVALS, seeds=(1,)),
    _d("curr3-lgrl-film-ent0.001-reh0.25", "entropy", 1_000_000, "--curriculum", CURRICULUM_3, "--method", "lgrl",
       "--lr", "1e-3", "--text-fusion", "film", "--entropy-coef", "0.001", "--curriculum-stage-frames", "300000",
       "--curriculum-rehearsal", "0.25", evals=CURRICULUM_EVALS, seeds=(1,)),
    # With 0.001 everywhere S3R1 never starts (its key is behind a closed door that no subgoal
    # names: `toggle` has to be found by trying). Entropy by env: 0.001 on the GoTo stages only.
    _d("curr3-lgrl-film-entgoto-reh0.25", "entropy", 1_000_000, "--curriculum", CURRICULUM_3, "--method", "lgrl",
       "--lr", "1e-3", "--text-fusion", "film", "--entropy-coef-env", ENTROPY_GOTO, "--curriculum-stage-frames", "300000",
       "--curriculum-rehearsal", "0.25", evals=CURRICULUM_EVALS, seeds=(1,)),
    _d("curr3-lgrl-film-entgoto-reh0.1", "entropy", 1_000_000, "--curriculum", CURRICULUM_3, "--method", "lgrl",
       "--lr", "1e-3", "--text-fusion", "film", "--entropy-coef-env", ENTROPY_GOTO, "--curriculum-stage-frames", "300000",
       "--curriculum-rehearsal", "0.1", evals=CURRICULUM_EVALS, seeds=(1,)),
    # In the tuned runs GoToObject never reached 0.95 after GoToDoor (0.87-0.90 when its 1M-frame
    # budget ran out), where alone it passes 0.95 by 450k: the first two stages under the tuned
    # settings, without rehearsal, and with a lower learning rate.
    _d("curr2-lgrl-film-entgoto-reh0", "stage2", 700_000, "--curriculum", CURRICULUM_2, "--method", "lgrl",
       "--lr", "1e-3", "--text-fusion", "film", "--entropy-coef-env", ENTROPY_GOTO, "--curriculum-stage-frames", "1000000",
       "--curriculum-threshold", "0.95", evals=CURRICULUM_2_EVALS, seeds=(1,)),
    _d("curr2-lgrl-film-entgoto-reh0.25-lr3e-4", "stage2", 700_000, "--curriculum", CURRICULUM_2, "--method", "lgrl",
       "--lr", "3e-4", "--text-fusion", "film", "--entropy-coef-env", ENTROPY_GOTO, "--curriculum-stage-frames", "1000000",
       "--curriculum-threshold", "0.95", "--curriculum-rehearsal", "0.25", evals=CURRICULUM_2_EVALS, seeds=(1,)),
    # The tuned protocol's whole curriculum with its rehearsal slots given to the stages that slip
    # (--curriculum-rehearsal-weighting deficit): in the tuned runs GoToObject fell from about 0.88
    # to 0.6 on its even sixteenth of the slots, and both zero-shot envs need its skill.
    # (Stopped at 1,843,200 frames, on S3R2 after S3R1 paid nothing for its 1M frames: its budget.)
    _d("curr5-tuned-deficit", "rehearsal-weighting", 1_843_200, "--curriculum", CURRICULUM_5, "--method", "lgrl",
       "--curriculum-threshold", "0.95", *TUNED_ARGS, "--curriculum-rehearsal-weighting", "deficit",
       evals=CURRICULUM_5_EVALS, seeds=(1,)),
    # The same with the closed doors on the way named as subgoals (--door-subgoals all): S3R1's key
    # lies behind one, so `toggle` there is paid for instead of found by chance.
    _d("curr5-tuned-deficit-doors", "door-subgoals", 3_000_000, "--curriculum", CURRICULUM_5, "--method", "lgrl",
       "--curriculum-threshold", "0.95", *TUNED_ARGS, "--curriculum-rehearsal-weighting", "deficit",
       "--door-subgoals", "all", evals=CURRICULUM_5_EVALS),
    # After the fine curriculum each seed had lost one GoTo stage (s1 GoToDoor 0.54, s3 GoToObject
    # 0.46): its finished agent trained further on all five stages at once, at a lower lr, with
    # entropy 0.001 everywhere or only on the GoTo stages. "{seed}" is the job's seed.
    _d("consolidate-ent0.001", "consolidation", 500_000, "--init-from", FINE_AGENT, "--env", CURRICULUM_5,
       *CONSOLIDATE_ARGS, "--lr", "3e-4", "--entropy-coef", "0.001", evals=CURRICULUM_5_EVALS, seeds=(1, 3)),
    _d("consolidate-entgoto", "consolidation", 500_000, "--init-from", FINE_AGENT, "--env", CURRICULUM_5,
       *CONSOLIDATE_ARGS, "--lr", "3e-4", "--entropy-coef-env", ENTROPY_GOTO, evals=CURRICULUM_5_EVALS, seeds=(1, 3)),
    # Neither brought the lost stage back: each seed stayed in its mode. One change each from
    # consolidate-entgoto: the default entropy 0.01 on every stage (a near-deterministic wrong
    # policy needs exploration to leave it), or the curriculum's own lr 1e-3.
    _d("consolidate-ent0.01", "consolidation", 500_000, "--init-from", FINE_AGENT, "--env", CURRICULUM_5,
       *CONSOLIDATE_ARGS, "--lr", "3e-4", evals=CURRICULUM_5_EVALS, seeds=(1, 3)),
    _d("consolidate-entgoto-lr1e-3", "consolidation", 500_000, "--init-from", FINE_AGENT, "--env", CURRICULUM_5,
       *CONSOLIDATE_ARGS, "--lr", "1e-3", "--entropy-coef-env", ENTROPY_GOTO, evals=CURRICULUM_5_EVALS, seeds=(1, 3)),
    # A lost stage does not come back, so keep it from being lost: the fine protocol with each
    # stage's policy, frozen when it was left, as a teacher on that stage's rehearsal frames.
    _d("curr5-fine-distill1", "distillation", 4_000_000, "--curriculum", CURRICULUM_5, "--method", "lgrl",
       "--curriculum-threshold", "0.95", *FINE_ARGS, "--curriculum-distill", "1.0", evals=CURRICULUM_5_EVALS),
    # The teachers still lose the GoTo stages while rehearsal is closed on S3R1 and S3R2: keep the
    # rehearsal slots there, under the teachers' KL only (no PPO signal against `toggle`).
    _d("curr5-fine-distill1-closed", "distillation", 4_000_000, "--curriculum", CURRICULUM_5, "--method", "lgrl",
       "--curriculum-threshold", "0.95", *FINE_ARGS, "--curriculum-distill", "1.0", "--curriculum-rehearsal-closed", "distill",
       evals=CURRICULUM_5_EVALS),
    # Every agent so far walks softly: a third of its steps towards an object it sees are off
    # every shortest way, on the stages it trained on and off them ("Closing in on what it sees").
    # The subgoal reward pays a walk only at its end; distance shaping pays each step of it
    # (lgrl_trainer.grounding.shaping), on the GoToObject specialist.
    _specialist("shape0.01", "shaping", "--distance-shaping", "0.01"),
    _specialist("shape0.05", "shaping", "--distance-shaping", "0.05"),
    # Neither coefficient sharpened the walk. The lr has stayed constant in every run so far:
    # the same specialist with its lr annealed to 0 over the budget (CleanRL's anneal_lr).
    _specialist("lrlinear", "lr-schedule", "--lr-schedule", "linear"),
    # What a wasted step costs the return: about (1 - gamma) of it. At the paper's 0.99 a detour of a
    # few steps is worth under 1% against the noise of the episode's outcome; at 0.95 and 0.9,
    # five and ten times more.
    _specialist("gamma0.95", "gamma", "--gamma", "0.95"),
    _specialist("gamma0.9", "gamma", "--gamma", "0.9"),
    # gamma 0.95 made the specialist's walk shorter and its learning faster: the teachers protocol
    # with it (its subgoals, a door or an approach every few steps, bridge KeyCorridor's length).
    _teachers("gamma0.95", "gamma", "--gamma", "0.95"),
    # Under 0.95 S3R3 was solved in 40-47 steps, but UnlockPickup fell from 0.41-0.45 to 0.25: the
    # discount between the two.
    _teachers("gamma0.97", "gamma", "--gamma", "0.97"),
    # 0.95 and 0.97 stopped at the curriculum's end (2.3-2.7M frames), 0.99 trained the whole 4M:
    # the same 0.95 runs trained on to 4M on their last stage, to part the discount from the frames.
    _d("curr5-fine-distill1-gamma0.95-to4m", "gamma", 4_000_000, "--curriculum-train-on", evals=CURRICULUM_5_EVALS,
       continues="curr5-fine-distill1-gamma0.95"),
    # Up to a quarter of UnlockPickup's episodes are lost to a toggled box (Minigrid removes
    # it): on KeyCorridor a toggle in front of a key or ball costs a step and nothing more, and the
    # entropy bonus of 0.01 there keeps such toggles in the policy. The same at gamma 0.97 with
    # 0.001 on every stage: door subgoals now pay for the first toggle of S3R1's doors, which
    # 0.001 everywhere once kept from being tried.
    _teachers("gamma0.97-ent0.001", "entropy", "--gamma", "0.97", "--entropy-coef", "0.001"),
    # UnlockPickup's failures are walks into a room to an object out of view, which S3R3's
    # one-cell rooms never ask for. The larger KeyCorridors do; under the tuned protocol S4R3
    # learned nothing in 1M frames and its rehearsal lost S3R3. Now with door subgoals, approach
    # subgoals and stage teachers, at gamma 0.97 (S3R3 done in about 2.5M frames, not 4M+).
    _d("curr8-fine-distill1-gamma0.97", "larger", 6_000_000, *_teachers_args(CURRICULUM_8), "--gamma", "0.97",
       evals=CURRICULUM_8_EVALS),
    # It did not learn S4R3 either: its entropy went from 0.75 to 1.45 within 200k frames and its
    # success from 0.18 to 0.03, while S3R3, not rehearsed until S4R3 pays 0.5, fell to 0.39. The
    # same with the GoTo stages' entropy 0.001 on the larger stages too, and rehearsal slots that
    # carry the teachers' KL while closed (which kept the stages before: "Teachers while closed").
    _d("curr8-fine-distill1-gamma0.97-entlarge-closed", "larger", 6_000_000,
       *_teachers_args(CURRICULUM_8, f"{ENTROPY_GOTO},{ENTROPY_LARGER}"), "--gamma", "0.97",
       "--curriculum-rehearsal-closed", "distill", evals=CURRICULUM_8_EVALS),
    # S4R3 was learned (0.5-0.6), S5R3 and S6R3 little (0.2-0.3, 0.1-0.15), and S3R3 slipped to 0.8:
    # a larger stage that never pays 0.5 keeps its rehearsal distill-only for all its frames
    # (seed 2 from S4R3 on, seed 1 from S5R3 on), so the stages left get no reward signal. The
    # same with rehearsal opening after at most 300k frames on a stage (S3R1 paid 0.5 by 270k).
    _d("curr8-fine-distill1-gamma0.97-entlarge-closed-open300k", "larger", 6_000_000,
       *_teachers_args(CURRICULUM_8, f"{ENTROPY_GOTO},{ENTROPY_LARGER}"), "--gamma", "0.97",
       "--curriculum-rehearsal-closed", "distill", "--curriculum-rehearsal-after-frames", "300000",
       evals=CURRICULUM_8_EVALS),
    # That run with 0.001 on every stage became the larger protocol: UnlockPickup 0.79 (mean of 3),
    # but S3R3 0.89 in 100 steps and GoToObj in 12, where the five stages at gamma 0.95 took S3R3
    # in 34-40 steps. The larger protocol at gamma 0.95: a wasted step costs 5% of the return.
    _d("larger-gamma0.95", "larger", 6_000_000, *_teachers_args(CURRICULUM_8), "--entropy-coef", "0.001",
       "--gamma", "0.95", "--curriculum-rehearsal-closed", "distill", "--curriculum-rehearsal-after-frames", "300000",
       evals=CURRICULUM_8_EVALS),
    # Under the larger protocol no-guidance never solved an S3R1 episode in 1M frames, where under
    # the teachers protocol (entropy 0.01 on the KeyCorridor stages) it learned all five stages.
    # The larger protocol's flags with that 0.01 back: does it learn S3R1 again? Seed 1, to S3R3.
    _d("larger-no-guidance-ent0.01", "entropy", 2_500_000, *_no_guidance(_teachers_args(CURRICULUM_8)),
       "--gamma", "0.97", "--curriculum-rehearsal-closed", "distill", "--curriculum-rehearsal-after-frames", "300000",
       evals=CURRICULUM_5_EVALS, seeds=(1,)),
    # The larger protocol's agents walk S3R3 in 100 steps where the five stages at gamma 0.95 took
    # 34-40, and GoToObj in 12: a last phase on all eight stages at once (even slots, no
    # curriculum), from the published agents, at gamma 0.95 (a wasted step costs 5% of the
    # return) against the protocol's own 0.97 (the same extra frames, the discount unchanged).
    *(_d(f"polish8-gamma{g}", "polish", 1_000_000, "--init-from", LARGER_AGENT, "--env", CURRICULUM_8,
         *CONSOLIDATE_ARGS, "--lr", "3e-4", "--entropy-coef", "0.001", "--gamma", g, evals=CURRICULUM_8_EVALS)
      for g in ("0.95", "0.97")),
    # Every success got shorter in that 1M frames: the 0.97 runs trained on to 3M, to see whether
    # the phase's gains were still growing when it stopped.
    _d("polish8-gamma0.97-to3m", "polish", 3_000_000, evals=CURRICULUM_8_EVALS, continues="polish8-gamma0.97"),
    # The mixed agents fail on walks of several cells to an object not close by (GoToObj's far
    # starts, UnlockPickup's box across the second room), which the 6x6 GoToObject room never
    # asks for. The same phase with Minigrid's other registered GoToObject room, 8x8 with two
    # objects, in its slots (same env, larger room; not a zero-shot family).
    _d("polish8-goto8x8", "polish", 1_000_000, *POLISH_GOTO8X8_ARGS, evals=CURRICULUM_8_GOTO8X8_EVALS),
    # Their failed episodes, step by step: `forward` into a wall for the rest of the episode,
    # `toggle` at a box (which Minigrid then takes away), `toggle` at a locked door without its
    # key. Each action changes nothing there, and costs only its step. The same phase with a cost
    # for each such action.
    _d("polish8-goto8x8-noop0.01", "polish", 1_000_000, *POLISH_GOTO8X8_ARGS, "--noop-penalty", "0.01",
       evals=CURRICULUM_8_GOTO8X8_EVALS),
    # It cost UnlockPickup 0.08-0.23 and the larger KeyCorridors most of what they had. The 6x6
    # phase's gains went on growing to 3M frames on S3R3 (polish8-gamma0.97-to3m) but GoToObj lost
    # them; does the 8x8 room keep GoToObj while S3R3 grows?
    _d("polish8-goto8x8-to3m", "polish", 3_000_000, evals=CURRICULUM_8_GOTO8X8_EVALS,
       continues="polish8-goto8x8"),
    # The loops of one action hold for hundreds of steps: the LSTM is trained through 4 steps of
    # memory (--recurrence 4), too few to learn that 10 steps into a wall changed nothing. The
    # phase with gradients through 16.
    _d("polish8-goto8x8-rec16", "polish", 1_000_000, *POLISH_GOTO8X8_ARGS, "--recurrence", "16",
       evals=CURRICULUM_8_GOTO8X8_EVALS, seeds=(1, 2, 3)),
    # At recurrence 4 the phase's gains on S3R3 and UnlockPickup went on growing to 3M frames while
    # GoToObj fell on one seed (polish8-goto8x8-to3m); recurrence 16 held GoToObj on the seed that
    # had lost it. Does it hold GoToObj through 3M frames while S3R3 and UnlockPickup grow?
    _d("polish8-goto8x8-rec16-to3m", "polish", 3_000_000, evals=CURRICULUM_8_GOTO8X8_EVALS,
       continues="polish8-goto8x8-rec16", seeds=(1, 2, 3)),
    # It kept GoToObj, and won S3R3 (+0.03) and GoToObject 6x6 (past 0.95); UnlockPickup level.
    # Is 16 steps of memory enough? Gradients through the whole 32-step rollout (its longest).
    _d("polish8-goto8x8-rec32", "polish", 1_000_000, *POLISH_GOTO8X8_ARGS, "--recurrence", "32",
       evals=CURRICULUM_8_GOTO8X8_EVALS, seeds=(1, 2, 3)),
    # The published mixed-goto8x8-rec16-3m agents lose UnlockPickup walking to the box through the
    # door once the key is down, and putting the key down in the doorway. S6R3 asks for the same in
    # rooms of UnlockPickup's size, and the seed that solves most of it (s2, 0.3) solves most
    # UnlockPickup. 1M frames more on the eight stages with a third of the slots on S6R3 and a
    # sixth on S5R3 (even slots gave UnlockPickup level from 1M to 3M frames).
    _d("rec16-3m-large-weighted", "polish", 1_000_000, "--init-from", REC16_3M_AGENT,
       *GOTO8X8_PHASE_ARGS, "--recurrence", "16", "--env-weights", "1,1,1,1,1,1,2,4",
       evals=CURRICULUM_8_GOTO8X8_EVALS, seeds=(1, 3)),
    # Nothing there. The S3R3 target is the one the five-stage runs reach (gamma 0.95: 0.985-0.990)
    # and the eight-stage ones miss, where S3R3 has an eighth of the slots; its failures are the
    # search for the key. 1M frames with three tenths of the slots on S3R3, and the control the
    # S6R3 runs lacked: the same 1M frames from the same agents with even slots.
    _d("rec16-3m-s3r3-weighted", "polish", 1_000_000, "--init-from", REC16_3M_AGENT,
       *GOTO8X8_PHASE_ARGS, "--recurrence", "16", "--env-weights", "1,1,1,1,3,1,1,1",
       evals=CURRICULUM_8_GOTO8X8_EVALS, seeds=(1, 3)),
    _d("rec16-3m-even", "polish", 1_000_000, "--init-from", REC16_3M_AGENT, *GOTO8X8_PHASE_ARGS, "--recurrence", "16",
       evals=CURRICULUM_8_GOTO8X8_EVALS, seeds=(1, 3)),
)


@dataclass
class Job:
    diag: Diagnostic
    seed: int

    @property
    def key(self) -> str:
        return f"{self.diag.name}-s{self.seed}"

    @property
    def run_dir(self) -> Path:
        return RUNS / self.key

    @property
    def log_file(self) -> Path:
        return RUNS / f"{self.key}.log"

    def trained(self) -> bool:
        return (self.run_dir / "done.json").exists()

    def eval_json(self, env: str) -> Path:
        return self.run_dir / f"eval_{env}.json"

    def source(self) -> Job | None:
        """The finished run this one continues (Diagnostic.continues), if any."""
        if self.diag.continues is None:
            return None
        by_name = {d.name: d for d in DIAGNOSTICS}
        if self.diag.continues not in by_name:
            raise RuntimeError(f"{self.key} continues {self.diag.continues!r}, which is no diagnostic")
        return Job(by_name[self.diag.continues], self.seed)

    def copy_source(self) -> None:
        """Start a continuing run as a copy of its source's run directory, less what marks the
        source finished or evaluated (its done.json and eval JSONs), which this run writes anew."""
        src = self.source()
        if src is None or self.run_dir.exists():
            return
        if not src.trained():
            raise RuntimeError(f"{self.key} continues {src.key}, which has not finished training; run it first")
        shutil.copytree(src.run_dir, self.run_dir, ignore=shutil.ignore_patterns("done.json", "eval_*.json"))

    def train_argv(self) -> list[str]:
        resume = ["--resume"] if (self.run_dir / "run.json").exists() or self.diag.continues else []
        return [*_trainer(), "train", "--run-dir", str(self.run_dir), "--seed", str(self.seed),
                "--frames", str(self.diag.frames), "--no-tensorboard", *resume,
                *(a.format(seed=self.seed) for a in self.diag.args)]

    def eval_argv(self, env: str) -> list[str]:
        return [*_trainer(), "eval", "--checkpoint", str(self.run_dir), "--env", env, "--episodes", str(EVAL_EPISODES),
                "--batch", str(EVAL_BATCH), "--seed", "0", "--json", str(self.eval_json(env))]


def _trainer() -> list[str]:
    return [sys.executable, "-m", "lgrl_trainer.cli", "--log-level", "WARNING"]


STOP_GRACE_S = 120.0  # a trainer finishes its update and writes its checkpoint in well under this


class _Children:
    """The commands running for `run`'s jobs, so that a stop reaches them all (they would run on
    unattended otherwise, and a rerun would start a second trainer on the same run directory)."""

    def __init__(self) -> None:
        self._procs: set[subprocess.Popen] = set()
        self._lock = threading.Lock()
        self.stopping = threading.Event()

    def call(self, argv: list[str], log_file: Path) -> int:
        log_file.parent.mkdir(parents=True, exist_ok=True)
        with open(log_file, "a") as out, self._lock:
            if self.stopping.is_set():
                return 128 + signal.SIGTERM
            proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT)
            self._procs.add(proc)
        try:
            return proc.wait()
        finally:
            with self._lock:
                self._procs.discard(proc)

    def stop(self, grace_s: float = STOP_GRACE_S) -> None:
        """One SIGTERM to each, then SIGKILL to any still running after `grace_s`."""
        with self._lock:
            self.stopping.set()
            procs = list(self._procs)
        for proc in procs:
            proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for proc in procs:
            try:
                proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


CHILDREN = _Children()


def _run(argv: list[str], log_file: Path) -> int:
    return CHILDREN.call(argv, log_file)


def run_job(job: Job) -> str:
    """Train (or resume) the job's run, then evaluate it; the status line."""
    t0 = time.time()
    if CHILDREN.stopping.is_set():
        return f"{job.key}: not started (stopping)"
    if not job.trained():
        try:
            job.copy_source()
        except RuntimeError as exc:
            return str(exc)
        code = _run(job.train_argv(), job.log_file)
        if code != 0:
            return f"{job.key}: train exited {code}"
        (job.run_dir / "done.json").write_text(json.dumps({"frames": job.diag.frames, "wall_s": time.time() - t0}))
    for env in job.diag.evals:
        if not job.eval_json(env).exists():
            code = _run(job.eval_argv(env), job.log_file)
            if code != 0:
                return f"{job.key}: eval {env} exited {code}"
    return f"{job.key}: done in {time.time() - t0:.0f} s"


def run_all(jobs: list[Job], parallel: int) -> None:
    from concurrent.futures import ThreadPoolExecutor

    unwind_on_sigterm("stopping the running commands")  # into the stop below
    pool = ThreadPoolExecutor(parallel)
    try:
        for line in pool.map(run_job, jobs):
            print(line, flush=True)
            write_table(all_jobs())
    except (KeyboardInterrupt, SystemExit):
        print("stopping: one SIGTERM to each running command; rerun the same command to resume", file=sys.stderr, flush=True)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second one would cut the trainers' checkpoints short
        CHILDREN.stop()
        raise
    finally:
        pool.shutdown(wait=True)


def all_jobs(only: set[str] | None = None) -> list[Job]:
    """Every question's first seed before any second seed: a partial pass still answers each."""
    jobs = [Job(d, s) for d in DIAGNOSTICS if not only or d.name in only for s in d.seeds]
    return sorted(jobs, key=lambda j: j.diag.seeds.index(j.seed))


_SHORT = {env_id: short for short, env_id in ENV_ALIASES.items()}


def env_success(row: dict[str, str]) -> dict[str, float]:
    """Per-env rolling success of one log row (short names where there is one), for every env
    the run has played by then."""
    out = {}
    for key, value in row.items():
        parts = key.split("/")
        if len(parts) == 3 and parts[0] == "env" and parts[2] == "success_rate" and value not in ("", None):
            if int(float(row.get(f"env/{parts[1]}/episodes", 0) or 0)) > 0:
                out[_SHORT.get(parts[1], parts[1])] = float(value)
    return out


def job_summary(job: Job) -> dict:
    log = job.run_dir / "log.csv"
    rows = read_rows(log) if log.exists() else []
    last = rows[-1] if rows else {}
    evals = {}
    for env in job.diag.evals:
        if job.eval_json(env).exists():
            e = json.loads(job.eval_json(env).read_text())
            evals[env] = {"success_rate": e["success_rate"], "avg_steps": e["avg_steps"], "ci95": e["ci95"]}
    return {
        "name": job.diag.name, "question": job.diag.question, "seed": job.seed, "args": list(job.diag.args),
        "frames": int(last.get("frames", 0) or 0), "budget": job.diag.frames, "done": job.trained(),
        "final_rolling_success": float(last.get("charts/success_rate", 0) or 0),
        "final_env_success": env_success(last),
        "frames_to_0.5": frames_to_success(rows, 0.5), "frames_to_0.9": frames_to_success(rows, 0.9),
        "evals": evals,
    }


def _stored_rows() -> dict[tuple[str, int], dict]:
    """The committed summary's rows by (name, seed): what a run no longer on disk last showed."""
    path = RESULTS / "diagnosis.json"
    if not path.exists():
        return {}
    try:
        runs = json.loads(path.read_text())["runs"]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise SystemExit(f"{path}: not a diagnosis summary ({e}); fix or remove it before rewriting the table") from e
    return {(r["name"], r["seed"]): r for r in runs}


def write_table(jobs: list[Job]) -> None:
    """Rewrite the summary; a run whose directory is gone (a fresh machine) keeps its stored row."""
    stored = _stored_rows()
    rows = [job_summary(j) if j.run_dir.exists() or (j.diag.name, j.seed) not in stored
            else stored[(j.diag.name, j.seed)] for j in jobs]
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "diagnosis.json").write_text(json.dumps({"eval_episodes": EVAL_EPISODES, "runs": rows}, indent=2) + "\n")
    lines = ["| run | seed | frames | final rolling success | by env | frames to 0.5 / 0.9 | evaluations (success / steps) |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        ev = "; ".join(f"{k} {v['success_rate']:.3f} / {v['avg_steps']:.1f}" for k, v in r["evals"].items()) or "-"
        reach = f"{r['frames_to_0.5'] or '-'} / {r['frames_to_0.9'] or '-'}"
        state = "" if r["done"] else " (training)" if r["frames"] else " (not started)"
        frames = f"{r['frames']:,}{state}"
        by_env = "; ".join(f"{k} {v:.2f}" for k, v in r.get("final_env_success", {}).items()) or "-"
        lines.append(f"| {r['name']} | {r['seed']} | {frames} | {r['final_rolling_success']:.3f} | {by_env} | {reach} | {ev} |")
    (RESULTS / "diagnosis_table.md").write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m lgrl_trainer.diagnosis", description=__doc__.splitlines()[0])
    p.add_argument("command", choices=("run", "table", "list", "failures"),
                   help="failures: where a trained policy's episodes go wrong (lgrl_trainer.tools.failures)")
    p.add_argument("--only", default="", help="comma-separated diagnostic names (default: all)")
    p.add_argument("--jobs", type=int, default=1, help="runs at a time (default 1)")
    f = p.add_argument_group("failures")
    f.add_argument("--checkpoint", metavar="RUN_DIR", help="the run directory of a trained policy")
    f.add_argument("--env", help="env id or short name")
    f.add_argument("--episodes", type=int, default=100, help="episodes, seeds --seed.. (default 100)")
    f.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    f.add_argument("--json", default=None, help="write the report to this file too")
    f.add_argument("--mission-replace", metavar="OLD=NEW", default=None,
                   help="reword the mission the policy reads (not the planner's), e.g. box=ball")
    f.add_argument("--show", type=int, default=0, metavar="N",
                   help="add the first N failed episodes step by step to the report (default 0)")
    args = p.parse_args(argv)
    if args.command == "failures":
        if not args.checkpoint or not args.env:
            p.error("failures needs --checkpoint RUN_DIR and --env ENV")
        if args.show < 0:
            p.error(f"--show must be >= 0, got {args.show}")
        if not Path(args.checkpoint, "run.json").exists():
            p.error(f"--checkpoint {args.checkpoint}: not a run directory (no run.json)")
        from lgrl_trainer.tools import failures

        try:
            replace = failures.parse_replace(args.mission_replace)
        except ValueError as e:
            p.error(str(e))
        return failures.run(args.checkpoint, args.env, args.episodes, args.seed, args.json, replace, args.show)
    only = {n for n in args.only.split(",") if n} or None
    unknown = (only or set()) - {d.name for d in DIAGNOSTICS}
    if unknown:
        print(f"unknown diagnostic(s): {', '.join(sorted(unknown))}", file=sys.stderr)
        return 2
    jobs = all_jobs(only)
    if args.command == "list":
        for j in jobs:
            print(f"{j.key}: {' '.join(j.train_argv()[2:])}")
    elif args.command == "run":
        run_all(jobs, args.jobs)
    write_table(all_jobs())
    return 0


if __name__ == "__main__":
    sys.exit(main())
