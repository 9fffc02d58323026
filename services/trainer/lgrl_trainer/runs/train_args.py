"""The `train` command's flags, and the TrainConfig they make: from the flags for a new run,
from its run.json for a resumed one (a run keeps its settings; `lgrl_trainer.runs.train.run`
says which flags may change on --resume)."""

from __future__ import annotations

import argparse

from lgrl_planner.backends.rule import DOOR_SUBGOALS
from lgrl_trainer.rl.config import LR_SCHEDULES, METHODS, REHEARSAL_CLOSED, REHEARSAL_WEIGHTINGS, ModelConfig, PPOConfig, TrainConfig
from lgrl_trainer.rl.model import TEXT_FUSIONS
from lgrl_trainer.rl.text_layout import LEGACY_TEXT_LAYOUT, TEXT_LAYOUTS
from lgrl_trainer.runs.curriculum import MIN_EPISODES_TO_WEIGH, REWEIGH_EVERY_UPDATES
from lgrl_trainer.runs.progress import add_progress_argument


def _csv(value: str) -> list[str]:
    return [v.strip() for v in value.split(",") if v.strip()]


def _floats(value: str) -> list[float]:
    return [float(v) for v in _csv(value)]


def _env_floats(value: str) -> dict[str, float]:
    out = {}
    for item in _csv(value):
        name, _, number = (part.strip() for part in item.partition("="))
        try:
            if not name:
                raise ValueError
            out[name] = float(number)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected ENV=NUMBER, got {item!r}") from None
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    d, dp, dm = TrainConfig(), PPOConfig(), ModelConfig()
    p.add_argument("--env", type=_csv, default=d.envs, help="env id(s) or short names, comma-separated (see curriculum.py for the names)")
    p.add_argument("--env-weights", type=_floats, default=[], help="share of vector slots per --env, e.g. 1,3")
    p.add_argument("--curriculum", type=_csv, default=[], help="stages, e.g. GoToDoor,GoToObject,KeyCorridorS3R1 (replaces --env)")
    p.add_argument("--curriculum-threshold", type=float, default=d.curriculum_threshold)
    p.add_argument("--curriculum-final-threshold", type=float, default=None, metavar="RATE",
                   help="rolling success on the last stage that ends the run (default: --curriculum-threshold; "
                        "on --resume, the run's own unless given)")
    p.add_argument("--curriculum-train-on", action="store_true", default=None,
                   help="reaching the final threshold does not end the run: the last stage trains on to --frames "
                        "(may be given on --resume, to train a finished run on)")
    p.add_argument("--curriculum-window", type=int, default=d.curriculum_window, help="episodes in the rolling success window")
    p.add_argument("--curriculum-stage-frames", type=int, default=None,
                   help="promote a stage after this many frames on it even below the threshold (default 0: never; "
                        "on --resume, the run's own unless given)")
    p.add_argument("--curriculum-rehearsal", type=float, default=d.curriculum_rehearsal, metavar="SHARE",
                   help="share of the vector slots that keep playing the earlier stages after a promotion (default 0)")
    p.add_argument("--curriculum-rehearsal-after", type=float, default=d.curriculum_rehearsal_after, metavar="RATE",
                   help="rehearsal starts on a stage once its rolling success reaches RATE (over at least %d of its "
                        "episodes); until then every slot plays it (default 0: at once)" % MIN_EPISODES_TO_WEIGH)
    p.add_argument("--curriculum-rehearsal-after-frames", type=int, default=d.curriculum_rehearsal_after_frames, metavar="N",
                   help="rehearsal starts on a stage after N frames on it even below --curriculum-rehearsal-after's "
                        "RATE (default 0: it waits for the rate the whole stage)")
    p.add_argument("--curriculum-rehearsal-closed", choices=REHEARSAL_CLOSED, default=d.curriculum_rehearsal_closed,
                   help="before --curriculum-rehearsal-after is reached: no rehearsal slots (none, the default), or "
                        "rehearsal slots whose frames carry only the stage teachers' KL (distill; needs --curriculum-distill)")
    p.add_argument("--curriculum-rehearsal-weighting", choices=REHEARSAL_WEIGHTINGS, default=d.curriculum_rehearsal_weighting,
                   help="how the rehearsal slots are shared among the stages left: evenly (default), or by each stage's "
                        "deficit below the threshold, re-weighed every %d updates" % REWEIGH_EVERY_UPDATES)
    p.add_argument("--curriculum-distill", type=float, default=d.curriculum_distill, metavar="COEF",
                   help="on rehearsal episodes, pull the policy towards the one that left their stage, with this "
                        "weight on the KL (default 0: off; needs --curriculum-rehearsal)")
    p.add_argument("--method", choices=METHODS, default=d.method)
    p.add_argument("--subgoals", choices=("full", "partial"), default=d.subgoals, help="what the planner is shown")
    p.add_argument("--door-subgoals", choices=DOOR_SUBGOALS, default=d.door_subgoals,
                   help="closed doors on the way are subgoals of their own: on missions to a goal square only "
                        "(default), or on all; a planner service must be started with the same "
                        "LGRL_PLANNER_RULE_DOOR_SUBGOALS")
    p.add_argument("--approach-subgoals", action=argparse.BooleanOptionalAction, default=d.approach_subgoals,
                   help="\"go to X\" before each \"pick up X\" the agent does not face (default off); a planner "
                        "service must be started with the same LGRL_PLANNER_RULE_APPROACH_SUBGOALS")
    p.add_argument("--distance-shaping", type=float, default=d.distance_shaping, metavar="COEF",
                   help="add a potential-based term to the LGRL reward that pays each action's progress towards "
                        "the subgoal's object, COEF per action saved (default 0: the paper's reward; lgrl and "
                        "no-guidance only)")
    p.add_argument("--noop-penalty", type=float, default=d.noop_penalty, metavar="COST",
                   help="subtract COST from the LGRL reward for each action that changes nothing: a step into a "
                        "wall, a toggle or pick-up that does nothing (default 0: the paper's reward; lgrl and "
                        "no-guidance only)")
    p.add_argument("--frames", type=int, default=None, help=f"frame budget (default {d.frames}; on --resume, the run's own)")
    p.add_argument("--num-envs", "--procs", dest="num_envs", type=int, default=d.num_envs, help="envs stepped in parallel")
    p.add_argument("--rollout-len", type=int, default=d.rollout_len, help="steps per env per update")
    p.add_argument("--run-dir", default=d.run_dir)
    p.add_argument("--resume", action="store_true", help="continue the run in --run-dir from its last checkpoint")
    p.add_argument("--init-from", metavar="RUN_DIR", default=None,
                   help="start a new run from the weights of RUN_DIR's checkpoint (a published agent will do), with a "
                        "fresh optimizer; the model flags must give its architecture")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--planner-url", default=None, help="planner service URL, or several replicas comma-separated (spread and failover); "
                        "without it, subgoal methods use the in-process LocalPlanner")
    p.add_argument("--planner-deadline", type=float, default=d.planner_deadline_s, help="seconds of planner outage before checkpoint + exit")
    g = p.add_argument_group("planning off the critical path (with --planner-url; see lgrl_trainer.rl.slot_planning)")
    g.add_argument("--planner-sync", action=argparse.BooleanOptionalAction, default=None,
                   help="wait for every planner answer before the next step (default: off, envs go on while it answers)")
    g.add_argument("--planner-wait-ms", type=float, default=None,
                   help=f"a vector step waits this long for its answers while the planner's round trips fit in it "
                        f"(default {d.planner_wait_ms:g}: a planner on loopback answers in time, as if synchronous)")
    g.add_argument("--planner-max-in-flight", type=int, default=None,
                   help=f"planner batches in flight at once (default {d.planner_max_in_flight})")
    g.add_argument("--planner-max-lag", type=float, default=None,
                   help=f"seconds a request may stay unanswered before collection waits for it (default {d.planner_max_lag_s:g})")
    p.add_argument("--save-every", type=int, default=d.save_every, help="checkpoint every this many updates")
    p.add_argument("--target-success", type=float, default=None, help="stop once the rolling success rate reaches this")
    p.add_argument("--concurrent", action=argparse.BooleanOptionalAction, default=None,
                   help=f"collect in a subprocess during updates (default {d.concurrent})")
    p.add_argument("--threads", type=int, default=d.threads, help="torch threads per process")
    p.add_argument("--parallel-branches", action=argparse.BooleanOptionalAction, default=None,
                   help=f"PPO update: text branch on a second thread, same gradients (default {d.parallel_branches})")
    p.add_argument("--no-tensorboard", action="store_true")
    add_progress_argument(p)
    g = p.add_argument_group("PPO (paper defaults)")
    for name in ("lr", "gamma", "gae_lambda", "clip", "entropy_coef", "value_coef", "max_grad_norm"):
        g.add_argument("--" + name.replace("_", "-"), type=float, default=getattr(dp, name))
    for name in ("epochs", "batch_size", "recurrence"):
        g.add_argument("--" + name.replace("_", "-"), type=int, default=getattr(dp, name))
    g.add_argument("--norm-adv", action=argparse.BooleanOptionalAction, default=dp.norm_adv)
    g.add_argument("--lr-schedule", choices=LR_SCHEDULES, default=dp.lr_schedule,
                   help="constant (default, the paper's) or linear: from --lr down to 0 at the --frames budget")
    g.add_argument("--entropy-coef-env", type=_env_floats, default={}, metavar="ENV=COEF[,ENV=COEF]",
                   help="entropy coefficient of one env's samples in place of --entropy-coef, e.g. GoToDoor=0.001")
    g = p.add_argument_group("model sizes")
    for name in ("word_embedding", "text_hidden", "image_embedding", "memory_hidden", "head_hidden", "max_text_tokens"):
        g.add_argument("--" + name.replace("_", "-"), type=int, default=getattr(dm, name))
    g.add_argument("--text-fusion", choices=TEXT_FUSIONS, default=dm.text_fusion,
                   help=f"how text and image meet (default {dm.text_fusion}, the paper's; see lgrl_trainer.rl.model)")
    g.add_argument("--text-layout", choices=TEXT_LAYOUTS, default=dm.text_layout,
                   help=f"how the GRU reads mission and subgoal (default {dm.text_layout}; see lgrl_trainer.rl.text_layout)")


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    ppo = PPOConfig(**{k: getattr(args, k) for k in PPOConfig.__dataclass_fields__ if hasattr(args, k)})
    model = ModelConfig(**{k: getattr(args, k) for k in ModelConfig.__dataclass_fields__ if k not in ("vocab_size", "num_actions")})
    return TrainConfig(
        envs=args.env,
        env_weights=args.env_weights,
        curriculum=args.curriculum,
        curriculum_threshold=args.curriculum_threshold,
        curriculum_final_threshold=args.curriculum_final_threshold,
        curriculum_train_on=bool(args.curriculum_train_on),
        curriculum_window=args.curriculum_window,
        curriculum_stage_frames=args.curriculum_stage_frames or 0,
        curriculum_rehearsal=args.curriculum_rehearsal,
        curriculum_rehearsal_weighting=args.curriculum_rehearsal_weighting,
        curriculum_rehearsal_after=args.curriculum_rehearsal_after,
        curriculum_rehearsal_after_frames=args.curriculum_rehearsal_after_frames,
        curriculum_rehearsal_closed=args.curriculum_rehearsal_closed,
        curriculum_distill=args.curriculum_distill,
        method=args.method,
        subgoals=args.subgoals,
        door_subgoals=args.door_subgoals,
        approach_subgoals=args.approach_subgoals,
        distance_shaping=args.distance_shaping,
        noop_penalty=args.noop_penalty,
        frames=args.frames if args.frames is not None else TrainConfig.frames,
        num_envs=args.num_envs,
        rollout_len=args.rollout_len,
        seed=args.seed,
        run_dir=args.run_dir,
        init_from=args.init_from,
        planner_url=args.planner_url,
        planner_deadline_s=args.planner_deadline,
        **planner_options(args),
        save_every=args.save_every,
        target_success=args.target_success,
        concurrent=args.concurrent if args.concurrent is not None else TrainConfig.concurrent,
        threads=args.threads,
        parallel_branches=args.parallel_branches if args.parallel_branches is not None else TrainConfig.parallel_branches,
        model=model,
        ppo=ppo,
    )


PLANNER_OPTIONS = {"planner_sync": "planner_sync", "planner_wait_ms": "planner_wait_ms",
                   "planner_max_in_flight": "planner_max_in_flight", "planner_max_lag": "planner_max_lag_s"}


def planner_options(args: argparse.Namespace) -> dict:
    """The planning options given on the command line, as TrainConfig fields (absent: not given)."""
    return {field: getattr(args, arg) for arg, field in PLANNER_OPTIONS.items() if getattr(args, arg, None) is not None}


def config_from_dict(d: dict) -> TrainConfig:
    """A run's settings from its run.json (runs from before the split text layout read as joint)."""
    d = dict(d)
    model, ppo = ModelConfig(**{"text_layout": LEGACY_TEXT_LAYOUT, **d.pop("model")}), PPOConfig(**d.pop("ppo"))
    d.pop("frames_per_update", None), d.pop("num_updates", None)
    return TrainConfig(model=model, ppo=ppo, **d)
