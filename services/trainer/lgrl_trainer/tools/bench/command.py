"""`lgrl-trainer bench`: the command line, the whole run and its summary (see the package)."""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import torch

from lgrl_trainer.planning.planner_process import PlannerProcess
from lgrl_trainer.rl.text_layout import TEXT_LAYOUTS
from lgrl_trainer.tools.bench.envs import raw_env_fps, raw_env_fps_workers
from lgrl_trainer.tools.bench.latency import latency_figures
from lgrl_trainer.tools.bench.memory import ChildPeaks, _self_peak_kib
from lgrl_trainer.tools.bench.settings import BenchSettings, TrainFigures
from lgrl_trainer.tools.bench.training import combine, component_times, rollout_fps, train_fps

log = logging.getLogger(__name__)


def machine() -> dict:
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    import gymnasium
    import minigrid

    return {
        "cpu_count": os.cpu_count(), "cpus_usable": usable, "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(), "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
        "minigrid": minigrid.__version__, "gymnasium": gymnasium.__version__,
    }


def run_latency_only(s: BenchSettings, work_dir: Path) -> dict:
    torch.set_num_threads(s.threads)
    load_start, t_start = os.getloadavg(), time.perf_counter()
    out: dict = {"settings": asdict(s) | {"frames_per_update": s.frames_per_update}, "machine": machine()}
    with PlannerProcess(work_dir / "planner-data") as planner:
        out |= latency_figures(s, work_dir, planner.url)
    return out | {"bench_wall_s": time.perf_counter() - t_start, "load_average_start": list(load_start),
                  "load_average_end": list(os.getloadavg())}


def run_bench(s: BenchSettings, work_dir: Path) -> dict:
    """All figures of one bench run, as the JSON document it writes."""
    torch.set_num_threads(s.threads)
    load_start = os.getloadavg()
    t_start = time.perf_counter()
    out: dict = {"settings": asdict(s) | {"frames_per_update": s.frames_per_update}, "machine": machine()}
    log.info("raw env stepping: %s, %d steps", s.env, s.raw_steps)
    out["raw_env_fps"] = raw_env_fps(s.env, s.raw_steps, s.seed, fast_obs=False)
    out["raw_env_fps_fast_obs"] = raw_env_fps(s.env, s.raw_steps, s.seed, fast_obs=True)
    out["raw_env_fps_workers"] = raw_env_fps_workers(s.env, s.num_envs, s.raw_steps, s.seed)

    runs: dict[str, list[TrainFigures]] = {"base": [], "lgrl": []}
    with PlannerProcess(work_dir / "planner-data") as planner:
        with ChildPeaks(exclude={planner.proc.pid}) as children:
            for k in range(s.repeats):
                for method in ("base", "lgrl") if k % 2 == 0 else ("lgrl", "base"):
                    log.info("training %s, run %d of %d (%d warm-up updates, then about %d frames)%s", method, k + 1,
                             s.repeats, s.warmup_updates, s.frames // s.repeats,
                             f", rule planner over HTTP at {planner.url}" if method == "lgrl" else "")
                    url = planner.url if method == "lgrl" else None
                    runs[method].append(train_fps(s, method, work_dir / f"run-{method}-{k}", url))
        base, lgrl = combine(runs["base"]), combine(runs["lgrl"])
        learner_kib = _self_peak_kib()
        log.info("rollout only: %d rollouts per method", s.rollouts)
        out["rollout_fps_base"] = rollout_fps(s, "base", None)
        out["rollout_fps_lgrl"] = rollout_fps(s, "lgrl", planner.url)
        if s.planner_latency_ms:
            out |= latency_figures(s, work_dir, planner.url)
        out["planner_rss_mib"] = round(planner.peak_rss_mib(), 1)
    log.info("component times (base, in this process)")
    out["components"] = component_times(s)

    out.update({
        "train_fps_base": base.fps,
        "train_fps_lgrl": lgrl.fps,
        "lgrl_over_base": lgrl.fps / base.fps,
        "train_over_raw": base.fps / out["raw_env_fps"],
        "train_over_raw_fast_obs": base.fps / out["raw_env_fps_fast_obs"],
        "planner_requests_per_vector_step": lgrl.planner_calls_per_vector_step,
        "planner_items_per_vector_step": lgrl.planner_items_per_vector_step,
        "peak_rss_mib": round((learner_kib + children.max_child_kib()) / 1024, 1),
        "peak_rss_learner_mib": round(learner_kib / 1024, 1),
        "peak_rss_collector_mib": round(children.max_child_kib() / 1024, 1),
        "peak_rss_method": "VmHWM from /proc: this process (the learner) + the largest child (the collector)",
        "base": asdict(base),
        "lgrl": asdict(lgrl),
        "runs": {m: [asdict(r) for r in rs] for m, rs in runs.items()},
        "bench_wall_s": time.perf_counter() - t_start,
        "load_average_start": list(load_start),
        "load_average_end": list(os.getloadavg()),
    })
    return out


def _latencies(value: str) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in value.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected milliseconds separated by commas, e.g. 0,50,300; got {value!r}") from None
    if not out or any(v < 0 for v in out):
        raise argparse.ArgumentTypeError(f"latencies must be >= 0 ms, got {value!r}")
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = BenchSettings()
    p.add_argument("--env", default=d.env, help=f"env id or short name (default {d.env})")
    p.add_argument("--json", dest="json_out", default=None, help="write the figures here as JSON")
    p.add_argument("--frames", type=int, default=d.frames, help=f"measured frames per training run (default {d.frames})")
    p.add_argument("--warmup-updates", type=int, default=d.warmup_updates)
    p.add_argument("--num-envs", type=int, default=d.num_envs)
    p.add_argument("--rollout-len", type=int, default=d.rollout_len)
    p.add_argument("--recurrence", type=int, default=d.recurrence)
    p.add_argument("--raw-steps", type=int, default=d.raw_steps, help="env steps per raw measurement")
    p.add_argument("--rollouts", type=int, default=d.rollouts, help="rollouts timed per rollout-only figure")
    p.add_argument("--repeats", type=int, default=d.repeats, help="training runs per method, in ABBA order")
    p.add_argument("--threads", type=int, default=d.threads, help="torch threads per process")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--text-layout", choices=TEXT_LAYOUTS, default=d.text_layout,
                   help=f"the policy's text layout (default {d.text_layout}, the trainer's)")
    p.add_argument("--planner-latency-ms", type=_latencies, default=(), metavar="MS[,MS...]",
                   help="also measure lgrl training with every planner request delayed by each of these (0: loopback, "
                        "the baseline of lgrl_over_loopback_at_latency), e.g. 0,50,300")
    p.add_argument("--latency-only", action="store_true", help="with --planner-latency-ms: measure only those figures")
    p.add_argument("--parallel-branches", action=argparse.BooleanOptionalAction, default=d.parallel_branches,
                   help=f"the PPO update's text branch on a second thread (default: the trainer's, {d.parallel_branches})")


def format_latency(r: dict) -> list[str]:
    return [f"lgrl fps +{lat:>4} ms {fps:8.0f}  x{r['lgrl_over_loopback_at_latency'][lat]:.3f} of loopback, "
            f"{r['latency'][lat]['planner_latency_ms']:.0f} ms per call, "
            f"{100 * r['latency'][lat].get('planner_late_fraction', 0.0):.0f}% of answers late"
            for lat, fps in r.get("lgrl_fps_at_latency", {}).items()]


def format_summary(r: dict) -> str:
    if "train_fps_base" not in r:  # --latency-only
        return "\n".join([*format_latency(r), f"bench wall           {r['bench_wall_s']:8.0f}  s"])
    lines = [
        f"env {r['settings']['env']}: {r['settings']['num_envs']} envs x {r['settings']['rollout_len']} steps, "
        f"recurrence {r['settings']['recurrence']}, {r['machine']['cpus_usable']} cpus, load {r['load_average_start'][0]:.2f}",
        f"raw env fps          {r['raw_env_fps']:8.0f}  (fast obs {r['raw_env_fps_fast_obs']:.0f}, "
        f"worker layout {r['raw_env_fps_workers']:.0f})",
        f"rollout fps          {r['rollout_fps_base']:8.0f}  base, {r['rollout_fps_lgrl']:.0f} lgrl",
        f"train fps base       {r['train_fps_base']:8.0f}  (collect {r['base']['collect_s']:.3f} s, update "
        f"{r['base']['update_s']:.3f} s per update)",
        f"train fps lgrl       {r['train_fps_lgrl']:8.0f}  lgrl/base {r['lgrl_over_base']:.3f}",
        f"train / raw          {r['train_over_raw']:8.3f}",
        f"planner per vstep    {r['planner_requests_per_vector_step']:8.3f}  requests "
        f"({r['planner_items_per_vector_step']:.3f} plan items, {r['lgrl']['planner_latency_ms']:.1f} ms per call)",
        f"peak rss             {r['peak_rss_mib']:8.0f}  MiB (learner {r['peak_rss_learner_mib']:.0f} + collector "
        f"{r['peak_rss_collector_mib']:.0f})",
        "per update, in one process: collect {collect_s:.3f} s (env.step {collect_env_step_s:.3f}, policy "
        "{collect_policy_s:.3f}, rest {collect_rest_s:.3f}); PPO update {update_s:.3f} s (model forward "
        "{update_model_forward_s:.3f}, Adam {update_adam_s:.3f}, rest {update_rest_s:.3f})".format(**r["components"]),
        *format_latency(r),
        f"bench wall           {r['bench_wall_s']:8.0f}  s",
    ]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from lgrl_trainer.rl.config import resolve_env_id

    s = BenchSettings(
        env=resolve_env_id(args.env), frames=args.frames, warmup_updates=args.warmup_updates, num_envs=args.num_envs,
        rollout_len=args.rollout_len, recurrence=args.recurrence, raw_steps=args.raw_steps, rollouts=args.rollouts,
        repeats=max(1, args.repeats), threads=args.threads, seed=args.seed, text_layout=args.text_layout,
        parallel_branches=args.parallel_branches, planner_latency_ms=args.planner_latency_ms,
        latency_only=args.latency_only,
    )
    if s.latency_only and not s.planner_latency_ms:
        print("lgrl-trainer bench: --latency-only needs --planner-latency-ms", file=sys.stderr)
        return 2
    if s.rollout_len % s.recurrence or s.frames_per_update % 256:
        print(f"lgrl-trainer bench: rollout-len {s.rollout_len} must be a multiple of recurrence {s.recurrence}, and "
              f"num-envs x rollout-len ({s.frames_per_update}) a multiple of the PPO batch 256", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="lgrl-bench-") as tmp:
        result = run_latency_only(s, Path(tmp)) if s.latency_only else run_bench(s, Path(tmp))
    if args.json_out:
        path = Path(args.json_out)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result, indent=2) + "\n")
        log.info("wrote %s", path)
    print(format_summary(result))
    return 0
