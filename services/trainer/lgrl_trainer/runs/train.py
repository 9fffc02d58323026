"""`lgrl-trainer train`: subgoal-conditioned recurrent PPO on Minigrid, the worker command.

    lgrl-trainer train --env MiniGrid-UnlockPickup-v0 --method lgrl --frames 2000000 \\
        --planner-url http://127.0.0.1:8000 --run-dir runs/unlock-lgrl [--resume]

The loop, top to bottom: collect a rollout (planner asked at subgoal boundaries only), PPO
update on it, curriculum, log, checkpoint. With `--concurrent` (the default) the next rollout
is collected in a subprocess while the learner updates on the last one.

Exit codes: 0 done; 3 planner unreachable past its deadline (checkpoint saved, rerun with
--resume once the planner is back); 130/143 stopped by SIGINT/SIGTERM (checkpoint saved).
"""

from __future__ import annotations

import argparse
import copy
import logging
import random
import signal
import time
from collections import Counter, deque
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

from lgrl_planner.backends.rule import RuleOptions
from lgrl_trainer.planning.planner_client import warn_if_service_rules_differ
from lgrl_trainer.rl.buffer import RolloutBuffer
from lgrl_trainer.rl.config import TrainConfig, uses_subgoals
from lgrl_trainer.rl.distill import StageTeachers
from lgrl_trainer.rl.model import ACModel
from lgrl_trainer.rl.ppo import PPO
from lgrl_trainer.rl.rollout import CollectorProcess, CollectorSpec, InlineCollector, PlannerSpec, RolloutStats, is_planner_outage
from lgrl_trainer.rl.slot_planning import AsyncPlanning
from lgrl_trainer.rl.vec_env import Episode, assign_env_ids, vocab_size
from lgrl_trainer.runs.checkpoint import (
    CHECKPOINT_NAME,
    RUN_FILE,
    TrainState,
    check_vocab,
    load_checkpoint,
    new_run_id,
    read_run_file,
    save_checkpoint,
    set_rng_states,
    write_run_file,
)
from lgrl_trainer.runs.curriculum import MIN_EPISODES_TO_WEIGH, REWEIGH_EVERY_UPDATES, Curriculum
from lgrl_trainer.runs.settled import SettledEpisodes
from lgrl_trainer.runs.run_log import PER_ENV_METRICS, RunLog, per_env_columns
from lgrl_trainer.runs.train_args import (  # noqa: F401  (add_arguments: the command's, for lgrl_trainer.cli)
    add_arguments, config_from_args, config_from_dict, planner_options,
)
from lgrl_trainer.runs.usage import UsageError, check_env_ids, check_plannable

log = logging.getLogger(__name__)

EXIT_PLANNER_DOWN = 3


def _slot_counts(env_ids: list[str]) -> str:
    return ", ".join(f"{e} {n}" for e, n in Counter(env_ids).items())


def check_up_front(cfg: TrainConfig) -> None:
    """Before a run dir is written: the envs exist, and with a subgoal method the planner reads
    their missions (UsageError naming the env and why otherwise)."""
    envs = list(dict.fromkeys([*cfg.envs, *cfg.curriculum]))
    check_env_ids(envs)
    if uses_subgoals(cfg.method):
        check_plannable(envs)


ARCHITECTURE_FIELDS = ("word_embedding", "text_hidden", "image_embedding", "memory_hidden", "head_hidden",
                      "max_text_tokens", "text_layout", "text_fusion")  # ModelConfig's, less the vocabulary's and actions'


def check_init_from(cfg: TrainConfig) -> None:
    """--init-from names a run directory with a checkpoint whose model has this run's architecture
    (UsageError naming what differs otherwise)."""
    source = Path(cfg.init_from)
    if not (source / RUN_FILE).exists():
        raise UsageError(f"--init-from: {source} is not a run directory (no {RUN_FILE})")
    if not (source / CHECKPOINT_NAME).exists():
        raise UsageError(f"--init-from: {source} has no {CHECKPOINT_NAME} yet: nothing to start from")
    src_model = config_from_dict(read_run_file(source)["settings"]).model
    differ = [f for f in ARCHITECTURE_FIELDS if getattr(src_model, f) != getattr(cfg.model, f)]
    if differ:
        theirs = ", ".join(f"{f}={getattr(src_model, f)}" for f in differ)
        ours = ", ".join(f"{f}={getattr(cfg.model, f)}" for f in differ)
        raise UsageError(f"--init-from {source}: its model has {theirs}, this run's flags give {ours}; "
                         "pass the source run's architecture flags")


def build_model(cfg: TrainConfig) -> ACModel:
    return ACModel(replace(cfg.model, vocab_size=vocab_size()))


class _StopFlag:
    """SIGINT/SIGTERM set the flag; the loop checkpoints and exits after the current update."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._old = {s: signal.signal(s, self._handle) for s in (signal.SIGINT, signal.SIGTERM)}

    def _handle(self, signum, frame) -> None:
        if self.signum is not None:
            raise KeyboardInterrupt  # a second signal: stop now
        self.signum = signum
        log.warning("got %s: finishing this update, saving a checkpoint and stopping", signal.Signals(signum).name)

    def restore(self) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


class Trainer:
    def __init__(self, cfg: TrainConfig, run_id: str, resume: bool, tensorboard: bool = True,
                 progress: bool | None = None) -> None:
        self.cfg = cfg
        self.run_id = run_id
        self.run_dir = Path(cfg.run_dir)
        torch.set_num_threads(cfg.threads)
        random.seed(cfg.seed)
        np.random.seed(cfg.seed)
        torch.manual_seed(cfg.seed)
        self.model = build_model(cfg)
        self.ppo = PPO(self.model, cfg.ppo, parallel_branches=cfg.parallel_branches, distill_coef=cfg.curriculum_distill)
        self.teachers = StageTeachers(self.model) if cfg.curriculum_distill > 0 else None
        self.state = TrainState()
        self._said_finished = False
        if resume and (self.run_dir / CHECKPOINT_NAME).exists():
            self._resume()
        else:
            if resume:
                # Stopped before its first checkpoint (run.json is written first): nothing to load,
                # so the run starts again from update 0 under its own id and settings.
                log.warning("%s has no checkpoint yet: starting run %s again from update 0", self.run_dir, run_id)
            if cfg.init_from:
                self._load_initial_weights(Path(cfg.init_from))
        self.curriculum = (
            Curriculum(cfg.curriculum, cfg.curriculum_threshold, cfg.curriculum_window, self.state.stage,
                       cfg.curriculum_stage_frames, self.state.stage_start_frames, cfg.curriculum_final_threshold,
                       self.state.stage_results)
            if cfg.curriculum
            else None
        )
        # Every window below (and the curriculum's) takes episodes in the order they began, once
        # settled: a window of episodes in the order they finish reads high after the slots start
        # together (lgrl_trainer.runs.settled).
        self.settled = SettledEpisodes()
        # A resumed run goes on with the windows (and the rehearsal) it had at its checkpoint, so
        # a stop and a resume do not change what it plays or when it is promoted.
        self.recent: deque[Episode] = _window(self.state.windows.get(""), cfg.curriculum_window)
        self._rehearsal_open_stage: int | None = self.state.rehearsal_open_stage  # (--curriculum-rehearsal-after)
        # A mixed run's overall window is mostly its shortest env's episodes, and a curriculum's
        # holds the previous stage's (and rehearsal's) episodes: each env gets its own window too,
        # so the log says what the agent does on each.
        envs = list(dict.fromkeys(cfg.curriculum or cfg.envs))
        per_env = envs if len(envs) > 1 else []
        self.recent_by_env: dict[str, deque[Episode]] = {e: _window(self.state.windows.get(e), cfg.curriculum_window)
                                                         for e in per_env}
        # On resume, rows past the checkpoint's update (all of them, without a checkpoint) are dropped.
        self.runlog = RunLog(self.run_dir, tensorboard=tensorboard, resume_update=self.state.update if resume else None,
                             extra_columns=per_env_columns(per_env), progress=progress)

    def slot_env_ids(self) -> list[str]:
        if self.curriculum is not None:
            weights = None
            if self.cfg.curriculum_rehearsal_weighting == "deficit":
                weights = self.curriculum.deficit_weights({e: self._env_success(e) for e in self.recent_by_env})
            held = self._rehearsal_open() or self.cfg.curriculum_rehearsal_closed == "distill"
            rehearsal = self.cfg.curriculum_rehearsal if held else 0.0
            return self.curriculum.slot_env_ids(self.cfg.num_envs, rehearsal, weights)
        return assign_env_ids(self.cfg.envs, self.cfg.env_weights, self.cfg.num_envs)

    def _rehearsal_open(self) -> bool:
        """Rehearsal takes slots on this stage: at once, or (--curriculum-rehearsal-after) from the
        update its rolling success reaches the rate, or (--curriculum-rehearsal-after-frames) it has
        waited that many frames for it; it then stays open for the stage (a resumed run's too: the
        checkpoint keeps the stage it opened on)."""
        after, cur = self.cfg.curriculum_rehearsal_after, self.curriculum
        if after <= 0 or cur is None or self._rehearsal_open_stage == cur.stage:
            return True
        wait = self.cfg.curriculum_rehearsal_after_frames
        if cur.reached(after) or (wait > 0 and cur.frames_on_stage(self.state.frames) >= wait):
            self._rehearsal_open_stage = cur.stage
            return True
        return False

    def _ppo_weights(self, env_ids: list[str]) -> torch.Tensor | None:
        """Per slot, 1 where the PPO terms apply; 0 for a rehearsal slot while rehearsal is closed
        under --curriculum-rehearsal-closed distill (its frames carry the teachers' KL only).
        None: every slot is PPO's."""
        if self.cfg.curriculum_rehearsal_closed != "distill" or self.curriculum is None or self._rehearsal_open():
            return None
        current = self.curriculum.env_id
        return torch.tensor([float(e == current) for e in env_ids])

    def _env_success(self, env_id: str) -> float | None:
        """An env's rolling success, once its window holds enough episodes to weigh it by."""
        window = self.recent_by_env.get(env_id)
        if window is None or len(window) < min(MIN_EPISODES_TO_WEIGH, self.cfg.curriculum_window):
            return None
        return window_means(window)["success_rate"]

    def _reweigh(self, env_ids: list[str]) -> list[str]:
        """The slots again when rehearsal opens on this stage, and under the deficit weighting
        from the stages' current success. A change rebuilds every slot (their episodes end
        unfinished), hence only every REWEIGH_EVERY_UPDATES updates, and only when the counts move."""
        if self.curriculum is None:
            return env_ids
        stage = self.curriculum.stage
        if stage > 0 and self.cfg.curriculum_rehearsal_after > 0 and self._rehearsal_open_stage != stage:
            if self._rehearsal_open():
                env_ids = self.slot_env_ids()
                log.info("rehearsal opens on stage %d at rolling success %.3f, %d frames into it: slots %s", stage,
                         self.curriculum.success_rate, self.curriculum.frames_on_stage(self.state.frames),
                         _slot_counts(env_ids))
                return env_ids
            if self.cfg.curriculum_rehearsal_closed != "distill":
                return env_ids  # no rehearsal slots to weigh yet
        if self.cfg.curriculum_rehearsal_weighting != "deficit" or self.state.update % REWEIGH_EVERY_UPDATES:
            return env_ids
        new = self.slot_env_ids()
        if sorted(new) != sorted(env_ids):
            log.info("rehearsal slots re-weighed: %s", _slot_counts(new))
            return new
        return env_ids

    def _collector(self):
        cfg = self.cfg
        planner = None
        if uses_subgoals(cfg.method):
            asynchronous = None if cfg.planner_sync else AsyncPlanning(
                cfg.planner_wait_ms, cfg.planner_max_in_flight, cfg.planner_max_lag_s)
            rules = RuleOptions(door_subgoals=cfg.door_subgoals, approach=cfg.approach_subgoals)
            planner = PlannerSpec(cfg.planner_url, self.run_id, cfg.planner_deadline_s, asynchronous, rules)
            if cfg.planner_url:
                log.info("subgoals from the planner service at %s (run_id %s)", cfg.planner_url, self.run_id)
                warn_if_service_rules_differ(cfg.planner_url, cfg.door_subgoals, cfg.approach_subgoals,
                                             "this run's --door-subgoals / --approach-subgoals")
            else:
                log.info("no --planner-url: method %s uses the in-process LocalPlanner (rule backend, %s)", cfg.method, rules)
        # A different env seed stream per resume, so a resumed run does not replay its episodes.
        spec = CollectorSpec(cfg.method, cfg.subgoals, cfg.seed * 100_003 + self.state.update, self.model.layout, cfg.ppo.gamma, planner,
                             cfg.distance_shaping, cfg.noop_penalty)
        shape = (cfg.rollout_len, cfg.num_envs, cfg.model.max_text_tokens, self.model.memory_size)
        if cfg.concurrent:
            self.buffers = [RolloutBuffer(*shape, shared=True) for _ in range(2)]
            self.acting_model = copy.deepcopy(self.model).share_memory()
            return CollectorProcess(self.acting_model, spec, self.buffers, cfg.threads)
        self.buffers = [RolloutBuffer(*shape)]
        self.acting_model = self.model
        return InlineCollector(self.model, spec, self.buffers)

    def save(self) -> None:
        if self.curriculum is not None:
            self.state.stage = self.curriculum.stage
            self.state.stage_results = self.curriculum.results
        self.state.windows = {"": [asdict(e) for e in self.recent]} | {
            env_id: [asdict(e) for e in eps] for env_id, eps in self.recent_by_env.items()}
        self.state.rehearsal_open_stage = self._rehearsal_open_stage
        save_checkpoint(self.run_dir, self.model, self.ppo.optimizer, self.state, {"ppo_generator": self.ppo.generator.get_state(), "run_id": self.run_id,
                         "curriculum_rehearsal": self.cfg.curriculum_rehearsal,
                         "curriculum_rehearsal_weighting": self.cfg.curriculum_rehearsal_weighting,
                         "curriculum_rehearsal_after": self.cfg.curriculum_rehearsal_after,
                         "curriculum_rehearsal_after_frames": self.cfg.curriculum_rehearsal_after_frames,
                         "curriculum_rehearsal_closed": self.cfg.curriculum_rehearsal_closed,
                         **({"teachers": self.teachers.state_dict()} if self.teachers is not None else {})})

    def _resume(self) -> None:
        ckpt = load_checkpoint(self.run_dir)
        check_vocab(ckpt, self.run_dir, allow_growth=False)
        if "optimizer" not in ckpt:
            raise ValueError(f"{self.run_dir} holds a published agent (no optimizer state): it can be evaluated, "
                             "not resumed; train a new run instead (--init-from starts one from its weights)")
        self.model.load_state_dict(ckpt["model"])
        self.ppo.optimizer.load_state_dict(ckpt["optimizer"])
        self.state = ckpt["state"]
        set_rng_states(ckpt["rng"])
        if "ppo_generator" in ckpt["extra"]:
            self.ppo.generator.set_state(ckpt["extra"]["ppo_generator"])
        if self.teachers is not None:
            self.teachers.load_state_dict(ckpt["extra"].get("teachers", {}))
        log.info("resumed %s at update %d, %d frames, stage %d", self.run_id, self.state.update, self.state.frames,
                 self.state.stage)

    def _load_initial_weights(self, source: Path) -> None:
        """A new run's weights from another run's checkpoint; optimizer and counters start afresh."""
        ckpt = load_checkpoint(source)
        check_vocab(ckpt, source, allow_growth=True)
        self.model.load_state_dict(ckpt["model"])
        log.info("run %s starts from the weights of %s (%d frames there)", self.run_id, source, ckpt["state"].frames)

    def run(self) -> int:
        cfg = self.cfg
        stop = _StopFlag()
        collector = self._collector()
        try:
            return self._loop(collector, stop)
        except Exception as exc:
            if not is_planner_outage(exc):
                raise
            self.save()
            log.error(
                "the planner at %s stayed unreachable past the %.0f s deadline (%s). A checkpoint is saved in %s. "
                "Start the planner (lgrl-planner serve ...) and rerun the same command with --resume.",
                cfg.planner_url or "(in-process)", cfg.planner_deadline_s, exc, self.run_dir,
            )
            return EXIT_PLANNER_DOWN
        finally:
            stop.restore()
            collector.close()
            self.runlog.close()

    def _curriculum_ends_run(self) -> bool:
        """The last stage is at its final threshold: the run ends, or, with --curriculum-train-on,
        the log says so once per invocation and the run trains on."""
        if self.curriculum is None or not self.curriculum.finished:
            return False
        if not self.cfg.curriculum_train_on:
            log.info("curriculum finished at %d frames", self.state.frames)
            return True
        if not self._said_finished:
            log.info("curriculum finished at %d frames; training on to %d (--curriculum-train-on)",
                     self.state.frames, self.cfg.frames)
            self._said_finished = True
        return False

    def _loop(self, collector, stop: _StopFlag) -> int:
        cfg, state = self.cfg, self.state
        env_ids = self.slot_env_ids()
        played: dict[int, list[str]] = {}  # buffer -> the slots' envs of the rollout it holds
        ppo_weights: dict[int, torch.Tensor | None] = {}  # buffer -> its slots' PPO weights, as collected

        def start(buf: int, env_ids: list[str]) -> None:
            collector.start(buf, env_ids)
            played[buf], ppo_weights[buf] = env_ids, self._ppo_weights(env_ids)

        cur = 0
        start(cur, env_ids)
        t_start = t_last = time.perf_counter()
        while state.frames < cfg.frames:
            stats = collector.wait()
            if cfg.concurrent:
                self.acting_model.load_state_dict(self.model.state_dict())  # collector idle: safe to publish
                start(1 - cur, env_ids)
            t0 = time.perf_counter()
            teacher = self.teachers.targets(self.buffers[cur], played[cur]) if self.teachers is not None else None
            self.ppo.set_lr(self.ppo.lr_at(state.frames, cfg.frames))  # a resumed run computes the same value
            upd = self.ppo.update(self.buffers[cur], self._entropy_coefs(played[cur]), teacher, ppo_weights[cur])
            update_s = time.perf_counter() - t0
            state.update += 1
            state.frames += stats.frames
            state.episodes += len(stats.episodes)
            settled = self.settled.settle(stats.episodes, stats.epoch, stats.frontier)
            self.recent.extend(settled)
            for e in stats.episodes:
                if e.env_id in self.recent_by_env:
                    state.env_episodes[e.env_id] = state.env_episodes.get(e.env_id, 0) + 1
            for e in settled:
                if e.env_id in self.recent_by_env:
                    self.recent_by_env[e.env_id].append(e)
            left = self.curriculum.env_id if self.curriculum is not None else None
            if self.curriculum is not None and self.curriculum.record(settled, state.frames):
                state.stage, state.stage_start_frames = self.curriculum.stage, self.curriculum.stage_start_frames
                if self.teachers is not None:
                    self.teachers.add(left, self.model)
                    log.info("stage teacher for %s: the policy as it left the stage", left)
                env_ids = self.slot_env_ids()
                log.info("curriculum: promoted to stage %d (%s) at %d frames, by %s; slots %s", state.stage,
                         self.curriculum.env_id, state.frames, self.curriculum.promoted_by, _slot_counts(env_ids))
            else:
                env_ids = self._reweigh(env_ids)
            now = time.perf_counter()
            self.runlog.write(self._row(stats, upd, update_s, now - t_last, now - t_start), cfg.frames)
            t_last = now
            if state.update % cfg.save_every == 0:
                self.save()
            if stop.signum is not None:
                self.save()
                log.info("stopped at update %d (%d frames); resume with --resume", state.update, state.frames)
                return 128 + stop.signum
            if self._target_reached():
                log.info("rolling success %.3f >= target %.3f at %d frames", self._success(), cfg.target_success, state.frames)
                break
            if self._curriculum_ends_run():
                break
            if cfg.concurrent:
                cur = 1 - cur
            else:
                start(cur, env_ids)
        self.save()
        return 0

    def _entropy_coefs(self, env_ids: list[str]) -> torch.Tensor | None:
        """Each slot's entropy coefficient (None: --entropy-coef for all)."""
        by_env = self.cfg.ppo.entropy_coef_env
        if not by_env:
            return None
        return torch.tensor([by_env.get(e, self.cfg.ppo.entropy_coef) for e in env_ids])

    def _success(self) -> float:
        return sum(e.success for e in self.recent) / len(self.recent) if self.recent else 0.0

    def _target_reached(self) -> bool:
        t = self.cfg.target_success
        return t is not None and len(self.recent) == self.recent.maxlen and self._success() >= t

    def _row(self, stats: RolloutStats, upd, update_s: float, wall_s: float, elapsed_s: float) -> dict:
        ps = stats.planner
        return {
            "update": self.state.update,
            "frames": self.state.frames,
            "charts/stage": self.state.stage,
            "charts/env": self.curriculum.env_id if self.curriculum else ",".join(self.cfg.envs),
            "charts/episodes": self.state.episodes,
            **{f"charts/{k}": v for k, v in window_means(self.recent).items()},
            "planner/calls": ps.calls,
            "planner/requests": ps.requests,
            "planner/errors": ps.errors,
            "planner/no_plan": ps.no_plan,
            "planner/latency_ms": 1000 * ps.latency_s / ps.answered if ps.answered else 0.0,
            "planner/requests_per_vector_step": ps.calls / ps.vector_steps if ps.vector_steps else 0.0,
            "planner/late": ps.late,
            "planner/provisional": ps.provisional,
            "planner/dropped": ps.dropped,
            "planner/standby": ps.standby,
            "losses/policy_loss": upd.policy_loss,
            "losses/value_loss": upd.value_loss,
            "losses/entropy": upd.entropy,
            "losses/approx_kl": upd.approx_kl,
            "losses/clip_fraction": upd.clip_fraction,
            "losses/grad_norm": upd.grad_norm,
            "losses/distill_kl": upd.distill_kl,
            "time/fps": stats.frames / wall_s,
            "time/collect_s": stats.collect_s,
            "time/update_s": update_s,
            "time/elapsed_s": elapsed_s,
        } | self._per_env_row()

    def _per_env_row(self) -> dict[str, float | None]:
        """Each env's episode count and rolling means; the means are blank (None) while its window
        is empty: an env not played yet has no success rate, which 0.0 would misreport."""
        row: dict[str, float | None] = {}
        for env_id, eps in self.recent_by_env.items():
            means = window_means(eps) if eps else {}
            means["episodes"] = self.state.env_episodes.get(env_id, 0)
            row |= {f"env/{env_id}/{m}": means.get(m) for m in PER_ENV_METRICS}
        return row


def _window(episodes: list[dict] | None, size: int) -> deque[Episode]:
    """A rolling window of settled episodes, from a checkpoint's list of them (or empty)."""
    return deque((Episode(**e) for e in episodes or ()), maxlen=size)


def window_means(eps: deque[Episode]) -> dict[str, float]:
    """Return, success rate, length and subgoals, averaged over a rolling window of episodes
    (0.0 for an empty one)."""
    n = len(eps) or 1
    return {"return": sum(e.ret for e in eps) / n,
            "success_rate": sum(float(e.success) for e in eps) / n,
            "episode_length": sum(e.length for e in eps) / n,
            "subgoals_per_episode": sum(e.subgoals for e in eps) / n}


def run(args: argparse.Namespace) -> int:
    run_dir = Path(args.run_dir)
    if args.planner_url is not None:
        from lgrl_trainer.planning.planner_client import parse_planner_urls

        try:
            parse_planner_urls(args.planner_url)
        except ValueError as exc:
            raise UsageError(f"--planner-url: {exc}") from None
    if args.resume and (run_dir / "run.json").exists():
        info = read_run_file(run_dir)
        cfg = config_from_dict(info["settings"])
        # What may change on resume, when given: the budget, the stop rules (target, stage budget),
        # where the planner is, the process layout. Everything else is the run's own.
        given = {"frames": args.frames, "target_success": args.target_success, "planner_url": args.planner_url,
                 "concurrent": args.concurrent, "parallel_branches": args.parallel_branches,
                 "curriculum_stage_frames": args.curriculum_stage_frames,
                 "curriculum_final_threshold": args.curriculum_final_threshold,
                 "curriculum_train_on": args.curriculum_train_on}
        cfg = replace(cfg, run_dir=str(run_dir), **{k: v for k, v in given.items() if v is not None}, **planner_options(args))
        run_id = info["run_id"]
    elif args.resume:
        raise UsageError(f"--resume: {run_dir} is not a run directory (no run.json); train without --resume first")
    else:
        if (run_dir / "checkpoint.pt").exists() or (run_dir / "run.json").exists():
            raise UsageError(f"{run_dir} already holds a run: pass --resume to continue it, or choose another --run-dir")
        try:
            cfg = config_from_args(args)
        except ValueError as exc:  # settings that do not fit together: say which, no traceback
            raise UsageError(str(exc)) from None
        check_up_front(cfg)
        if cfg.init_from:
            check_init_from(cfg)
        run_id = new_run_id()
        write_run_file(run_dir, run_id, cfg.to_dict())
    log.info("run %s in %s: method %s, envs %s, %d frames, %d envs x %d steps per update",
             run_id, run_dir, cfg.method, cfg.curriculum or cfg.envs, cfg.frames, cfg.num_envs, cfg.rollout_len)
    try:
        trainer = Trainer(cfg, run_id, args.resume, tensorboard=not args.no_tensorboard, progress=args.progress)
    except ValueError as exc:  # a checkpoint that cannot be resumed (vocabulary, published agent): say why
        raise UsageError(str(exc)) from None
    return trainer.run()
