"""The command line of `python -m lgrl_trainer.experiments`: one subcommand per experiment."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from lgrl_trainer.rl.config import METHODS
from lgrl_trainer.tools.experiments import __doc__ as PACKAGE_DOC
from lgrl_trainer.tools.experiments.convergence import MIXED_EVAL_BATCH, run_convergence
from lgrl_trainer.tools.experiments.keycorridor import run_keycorridor, write_keycorridor_table
from lgrl_trainer.tools.experiments.robustness import ROBUSTNESS_ENV, run_robustness
from lgrl_trainer.tools.experiments.settings import (
    CONVERGENCE_FRAMES,
    CONVERGENCE_TASKS,
    EPISODES,
    KEYCORRIDOR_FRAMES,
    KEYCORRIDOR_STAGE_FRAMES,
    KEYCORRIDOR_THRESHOLD,
    NOISY_ERROR_RATE,
    ROBUSTNESS_RATES,
    SMALL_EPISODES,
    SMALL_FRAMES,
    ExperimentError,
    settings_from_args,
)
from lgrl_trainer.tools.experiments.transfer import PROTOCOL_NAMES as TRANSFER_PROTOCOLS
from lgrl_trainer.tools.experiments.transfer import run_transfer
from lgrl_trainer.tools.ray_tasks import RayStartError


def _ints(value: str) -> list[int]:
    return [int(v) for v in value.split(",") if v.strip()]


def _floats(value: str) -> list[float]:
    return [float(v) for v in value.split(",") if v.strip()]


def _names(value: str) -> list[str]:
    return [v.strip() for v in value.split(",") if v.strip()]


def _common(p: argparse.ArgumentParser, frames: int | None) -> None:
    if frames is not None:
        p.add_argument("--frames", "--budget", dest="frames", type=int, default=None,
                       help=f"frame budget per training run (default {frames:,}; --small: {SMALL_FRAMES})")
    else:
        p.set_defaults(frames=None)
    p.add_argument("--episodes", type=int, default=None, help=f"evaluation episodes (default {EPISODES}; --small: {SMALL_EPISODES})")
    p.add_argument("--methods", type=_names, default=None, help=f"comma-separated (default all: {','.join(METHODS)})")
    p.add_argument("--seeds", type=_ints, default=None, help="training seeds (convergence; default 1,2,3; --small: 1,2)")
    p.add_argument("--tasks", type=_names, default=None, help=f"convergence tasks (default {','.join(CONVERGENCE_TASKS)})")
    p.add_argument("--jobs", type=int, default=None,
                   help="tasks at a time (default: 2 on local Ray, one per core here; on a cluster, as its CPUs allow)")
    p.add_argument("--ray-address", default=None, metavar="ADDRESS",
                   help="run the trainings and evaluations on this Ray cluster (HOST:PORT or ray://...); default: local Ray")
    p.add_argument("--task-cpus", type=float, default=1.0, help="CPUs each training run or evaluation declares to Ray (default 1)")
    p.add_argument("--planner-url", default=None,
                   help="keycorridor, convergence: use this planner (or comma-separated replicas) instead of starting one "
                        "on loopback; needed when tasks run on other hosts")
    p.add_argument("--curriculum-threshold", type=float, default=KEYCORRIDOR_THRESHOLD,
                   help=f"keycorridor: rolling success that promotes a stage and ends the run (default {KEYCORRIDOR_THRESHOLD})")
    p.add_argument("--curriculum-stage-frames", type=int, default=None,
                   help=f"keycorridor: frames after which a stage is promoted below the threshold "
                        f"(default {KEYCORRIDOR_STAGE_FRAMES:,}; --small: 0, none)")
    p.add_argument("--noisy-error-rate", type=float, default=NOISY_ERROR_RATE,
                   help=f"keycorridor: error rate of the noisy-rule evaluation row (default {NOISY_ERROR_RATE})")
    p.add_argument("--error-rates", type=_floats, default=None,
                   help=f"robustness: noisy-rule error rates (default {','.join(f'{r:g}' for r in ROBUSTNESS_RATES)})")
    p.add_argument("--eval-batch", type=int, default=None, metavar="N",
                   help="episodes in lockstep per evaluation (eval --batch: much faster, other draws, same statistics); "
                        f"default 1 for keycorridor and robustness, as their committed results, {MIXED_EVAL_BATCH} for "
                        "mixed convergence. An existing evaluation JSON is kept: delete it to redo it")
    p.add_argument("--results-dir", type=Path, default=None, help="default results/ (--small: runs/small/results)")
    p.add_argument("--runs-dir", type=Path, default=None, help="default runs/ (--small: runs/small/runs)")
    p.add_argument("--small", action="store_true", help="tiny budgets to test the plumbing (never a result)")
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="robustness: the run dir to evaluate (default: the keycorridor lgrl run)")
    p.add_argument("--env", default=None, help=f"robustness: the env, a short name (default {ROBUSTNESS_ENV})")
    p.add_argument("--dry-run", action="store_true", help="print the commands that would run, run nothing")
    p.add_argument("--publish-only", action="store_true",
                   help="keycorridor, convergence: write results/ (logs, plots, tables, status) from the runs as they "
                        "stand, finished or not; train and evaluate nothing (safe while the experiment runs)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="experiment", required=True, metavar="EXPERIMENT")
    for name, frames, text in (
        ("keycorridor", KEYCORRIDOR_FRAMES, "paper 4.4: curriculum to KeyCorridorS3R3, four methods, Table 2 evaluations"),
        ("convergence", CONVERGENCE_FRAMES, "paper 4.5: UnlockPickup alone and mixed 1:3 with GoToObject, learning curves"),
        ("transfer", KEYCORRIDOR_FRAMES, "keycorridor under the tuned protocol (lgrl_trainer.tools.transfer): published agents"),
        ("robustness", None, "the keycorridor lgrl agent with noisy-rule subgoals at several error rates"),
        ("table", None, "re-render results/keycorridor/table.md and table.json from the eval JSONs"),
    ):
        _common(sub.add_parser(name, help=text, description=text), frames)
    sub.choices["transfer"].add_argument("--check", action="store_true",
                                         help="re-evaluate the published agents and compare with the committed JSONs")
    sub.choices["robustness"].add_argument("--check", action="store_true",
                                           help="re-evaluate the agent at each error rate and compare with the committed JSONs")
    sub.choices["transfer"].add_argument("--protocol", choices=TRANSFER_PROTOCOLS, default=TRANSFER_PROTOCOLS[0],
                                         help="tuned (default); fine: tuned with finer rule plans (doors and approaches as "
                                              "subgoals) and rehearsal that waits; teachers: fine with stage teachers; larger: "
                                              "teachers on the whole curriculum to S6R3, 6M frames; mixed: the larger agents trained "
                                              "on for 1M frames with every stage at once; mixed-3m: the same for 3M frames; "
                                              "mixed-goto8x8: mixed with GoToObject's 8x8 room; mixed-goto8x8-rec16: that with the "
                                              "LSTM trained through 16 steps; mixed-goto8x8-rec16-3m: the same for 3M frames; "
                                              "s3r3-weighted: those agents 1M frames more with S3R3 weighted up; s3r3-weighted-2m: "
                                              "1M frames more of it; paper: the "
                                              "paper's hyperparameters, agents published (lgrl_trainer.tools.transfer)")


def run(args: argparse.Namespace) -> int:
    default_frames = {"keycorridor": KEYCORRIDOR_FRAMES, "transfer": KEYCORRIDOR_FRAMES,
                      "convergence": CONVERGENCE_FRAMES}.get(args.experiment, 0)
    try:
        if args.experiment != "robustness" and (args.checkpoint or args.env):
            raise ExperimentError("--checkpoint and --env are options of robustness")
        if args.planner_url and args.experiment not in ("keycorridor", "convergence", "transfer"):
            raise ExperimentError("--planner-url is an option of keycorridor, convergence and transfer (robustness starts a planner per error rate)")
        if args.publish_only and args.experiment not in ("keycorridor", "convergence", "transfer"):
            raise ExperimentError("--publish-only is an option of keycorridor, convergence and transfer")
        s = settings_from_args(args, default_frames)
        if args.experiment == "keycorridor":
            return run_keycorridor(s)
        if args.experiment == "convergence":
            return run_convergence(s)
        if args.experiment == "transfer":
            return run_transfer(s, args.protocol, check=args.check, frames=args.frames)
        if args.experiment == "robustness":
            return run_robustness(s, checkpoint=args.checkpoint, env=args.env or ROBUSTNESS_ENV, check=args.check)
        write_keycorridor_table(s.results / "keycorridor", s.noisy_error_rate)
        print((s.results / "keycorridor" / "table.md").read_text())
        return 0
    except (ExperimentError, RayStartError) as exc:
        print(f"experiments {args.experiment}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m lgrl_trainer.experiments", description=PACKAGE_DOC.splitlines()[0])
    parser.add_argument("--log-level", default="INFO")
    add_arguments(parser)
    args = parser.parse_args(argv)
    from lgrl_trainer.logging_setup import configure_logging

    configure_logging(args.log_level)
    return run(args)
