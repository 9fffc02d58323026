"""`lgrl-trainer bench`: the trainer's throughput figures, all measured in one run on one machine.

    lgrl-trainer bench --env MiniGrid-UnlockPickup-v0 --json results/bench/unlockpickup.json

What it measures, in this order (warm-up excluded from every timing):
- `raw_env_fps`: Minigrid as shipped, one process, random actions, autoreset; beside it
  `raw_env_fps_fast_obs`, the same env with the trainer's bit-identical observation
  (lgrl_trainer.grounding.observation), which is what the trainer's envs run;
- `raw_env_fps_workers`: the trainer's worker layout: the collector subprocess steps all
  `--num-envs` envs (built as EnvSlots builds them) in one flat loop with random actions while
  the main process idles;
- `train_fps_base` / `train_fps_lgrl`: the real training loop (`train.Trainer.run`, concurrent
  collector and all), `lgrl` with the rule planner over HTTP on loopback: the bench starts
  `lgrl-planner serve` on a free port with a temporary data dir and stops it afterwards;
  the FPS is frames over wall time between the end of the warm-up updates and the last update;
  each method runs `--repeats` times in ABBA order (base lgrl lgrl base), so a load that
  drifts during the bench weighs on both alike;
- `rollout_fps_base` / `rollout_fps_lgrl`: collection alone (env steps + batched policy
  inference, no update), the trainer's Collector in this process;
- planner requests (HTTP calls) and plan items per vector step, from the lgrl runs;
- `components`: where one update's time goes, base, in this process (env.step, policy,
  the rest of collection; the PPO update's model forward, Adam and the rest);
- `lgrl_fps_at_latency` / `lgrl_over_loopback_at_latency` (with `--planner-latency-ms 0,50,300`):
  the lgrl training FPS with every planner request delayed by that many ms (the bench starts
  `lgrl-trainer latency-proxy` in front of its planner; 0 is the planner itself, on loopback),
  and each over the loopback FPS of the same bench run; the latencies run in ABBA order too
  (0 50 300 300 50 0), so a drifting load weighs on all of them alike. `--latency-only` skips
  the other figures;
- `peak_rss_mib`: the trainer's peak resident memory: VmHWM (Linux /proc) of this process,
  which is the learner, plus the VmHWM of each of its child processes (the collector and
  multiprocessing's resource tracker) sampled while training runs; the planner service is
  not the trainer's and is reported apart (`planner_rss_mib`).
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import multiprocessing as mp
import os
import platform
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from lgrl_trainer.planning.planner_process import PlannerProcess
from lgrl_trainer.rl.config import ModelConfig, TrainConfig
from lgrl_trainer.rl.text_layout import TEXT_LAYOUTS

log = logging.getLogger(__name__)

DEFAULT_ENV = "MiniGrid-UnlockPickup-v0"


@dataclass
class BenchSettings:
    env: str = DEFAULT_ENV
    frames: int = 131_072
    """frames measured per method (base, lgrl), split over its repeats, warm-up updates excluded."""
    warmup_updates: int = 3
    """updates of each training run left out of its timing (collector start-up, first rollouts)."""
    num_envs: int = 64
    rollout_len: int = 32
    recurrence: int = 4
    raw_steps: int = 30_000
    """env steps of each raw measurement."""
    rollouts: int = 8
    """rollouts timed for each rollout-only figure (one more is run first as warm-up)."""
    repeats: int = 2
    """training runs per method, each of frames / repeats, in the order base lgrl lgrl base ...
    (ABBA), so that a load that drifts during the bench weighs on both methods alike."""
    threads: int = 1
    """torch threads per process, as the trainer's default."""
    seed: int = 1
    text_layout: str = ModelConfig.text_layout
    """how the policy's GRU reads mission and subgoal (the trainer's default; `joint` for comparison)."""
    parallel_branches: bool = TrainConfig.parallel_branches
    """the PPO update's text branch on a second thread (the trainer's default)."""
    planner_latency_ms: tuple[float, ...] = ()
    """planner delays (ms per request) to measure lgrl training at; 0 is loopback, the baseline."""
    latency_only: bool = False
    """measure only the planner-latency figures."""

    @property
    def frames_per_update(self) -> int:
        return self.num_envs * self.rollout_len


@dataclass
class TrainFigures:
    fps: float
    updates: int
    frames: int
    """measured frames (warm-up excluded), over all runs of the method."""
    seconds: float
    """wall time of the measured updates."""
    collect_s: float
    """mean rollout collection time per update (in the collector)."""
    update_s: float
    """mean PPO update time per update (in the learner)."""
    planner_calls_per_vector_step: float
    planner_items_per_vector_step: float
    planner_latency_ms: float
    """mean round trip of one planner call (one /v1/plan/batch request), as the collector saw it."""
    success_rate: float
    planner_late_fraction: float = 0.0
    """plan items whose answer missed its vector step's wait (the envs went on without it)."""


# -- memory -------------------------------------------------------------------------------------


def _vm_hwm_kib(pid: int | str) -> int:
    """Peak resident set (VmHWM) of a live process, in KiB; 0 if it is gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        pass
    return 0


def _self_peak_kib() -> int:
    hwm = _vm_hwm_kib("self")
    if hwm:
        return hwm
    import resource  # not Linux /proc: ru_maxrss (KiB on Linux, bytes on macOS)

    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss // 1024 if sys.platform == "darwin" else rss


def _children(pid: int) -> list[int]:
    kids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                stat = f.read()
        except OSError:
            continue
        # the command name may hold spaces: the fields after its closing ")" are fixed
        if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
            kids.append(int(entry))
    return kids


class ChildPeaks:
    """Samples the VmHWM of this process's children (except `exclude`) while it runs."""

    def __init__(self, exclude: set[int], every_s: float = 0.25) -> None:
        self.exclude = exclude
        self.every_s = every_s
        self.peaks: dict[int, int] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-rss", daemon=True)

    def __enter__(self) -> ChildPeaks:
        if os.path.isdir("/proc"):
            self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()

    def _run(self) -> None:
        me = os.getpid()
        while not self._stop.wait(self.every_s):
            for pid in _children(me):
                if pid not in self.exclude:
                    self.peaks[pid] = max(self.peaks.get(pid, 0), _vm_hwm_kib(pid))

    def max_child_kib(self) -> int:
        return max(self.peaks.values(), default=0)


# -- raw env stepping ---------------------------------------------------------------------------


def raw_env_fps(env_id: str, steps: int, seed: int, fast_obs: bool) -> float:
    """Steps per second of one env, random actions, reset on episode end; 10% warm-up."""
    import gymnasium as gym
    import minigrid  # noqa: F401

    from lgrl_trainer.grounding.observation import install_fast_obs

    env = gym.make(env_id).unwrapped
    if fast_obs:
        install_fast_obs(env)
    env.reset(seed=seed)
    actions = np.random.default_rng(seed).integers(0, env.action_space.n, size=steps + steps // 10).tolist()
    warm = steps // 10
    t0 = 0.0
    for k, a in enumerate(actions):
        if k == warm:
            t0 = time.perf_counter()
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    fps = steps / (time.perf_counter() - t0)
    env.close()
    return fps


def _workers_main(conn, env_id: str, num_envs: int, steps: int, seed: int) -> None:
    from lgrl_trainer.rl.vec_env import make_env

    envs = [make_env(env_id) for _ in range(num_envs)]
    for i, env in enumerate(envs):
        env.reset(seed=seed + i)
    rng = np.random.default_rng(seed)
    rounds = max(1, steps // num_envs)
    warm = max(1, rounds // 10)
    t0 = 0.0
    for r in range(rounds + warm):
        if r == warm:
            t0 = time.perf_counter()
        for env, a in zip(envs, rng.integers(0, 7, size=num_envs).tolist()):
            _, _, term, trunc, _ = env.step(a)
            if term or trunc:
                env.reset()
    conn.send(rounds * num_envs / (time.perf_counter() - t0))
    conn.close()


def raw_env_fps_workers(env_id: str, num_envs: int, steps: int, seed: int) -> float:
    """The trainer's layout: one collector subprocess steps all envs; this process waits."""
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_workers_main, args=(child, env_id, num_envs, steps, seed), name="bench-workers")
    proc.start()
    child.close()
    try:
        return float(parent.recv())
    finally:
        proc.join(timeout=30)
        parent.close()


# -- the planner service --------------------------------------------------------------------------


# -- rollouts and training ------------------------------------------------------------------------


def _train_config(s: BenchSettings, method: str, run_dir: Path, planner_url: str | None) -> TrainConfig:
    from lgrl_trainer.rl.config import PPOConfig

    updates = s.warmup_updates + max(1, -(-s.frames // (s.frames_per_update * s.repeats)))
    return TrainConfig(
        envs=[s.env], method=method, frames=updates * s.frames_per_update, num_envs=s.num_envs,
        rollout_len=s.rollout_len, seed=s.seed, run_dir=str(run_dir), planner_url=planner_url,
        threads=s.threads, ppo=PPOConfig(recurrence=s.recurrence), model=ModelConfig(text_layout=s.text_layout),
        parallel_branches=s.parallel_branches,
    )


def train_fps(s: BenchSettings, method: str, run_dir: Path, planner_url: str | None) -> TrainFigures:
    """The real loop (Trainer.run) for warm-up + measured updates; figures from its log.csv."""
    from lgrl_trainer.runs.checkpoint import new_run_id, write_run_file
    from lgrl_trainer.runs.train import Trainer

    cfg = _train_config(s, method, run_dir, planner_url)
    run_id = new_run_id()
    write_run_file(run_dir, run_id, cfg.to_dict())
    code = Trainer(cfg, run_id, resume=False, tensorboard=False).run()
    if code != 0:
        raise RuntimeError(f"the {method} training run exited with code {code} (see the log above)")
    with open(run_dir / "log.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    w = min(s.warmup_updates, len(rows) - 1)
    measured = rows[w:] if w > 0 else rows
    t0 = float(rows[w - 1]["time/elapsed_s"]) if w > 0 else 0.0
    f0 = int(rows[w - 1]["frames"]) if w > 0 else 0
    frames, seconds = int(rows[-1]["frames"]) - f0, float(rows[-1]["time/elapsed_s"]) - t0
    mean = lambda key: sum(float(r[key]) for r in measured) / len(measured)
    calls = sum(int(r["planner/calls"]) for r in measured)
    items = sum(int(r["planner/requests"]) for r in measured)
    vector_steps = len(measured) * s.rollout_len
    latency_ms = sum(float(r["planner/latency_ms"]) * int(r["planner/calls"]) for r in measured) / calls if calls else 0.0
    return TrainFigures(
        fps=frames / seconds, updates=len(measured), frames=frames, seconds=seconds,
        collect_s=mean("time/collect_s"), update_s=mean("time/update_s"),
        planner_calls_per_vector_step=calls / vector_steps, planner_items_per_vector_step=items / vector_steps,
        planner_latency_ms=latency_ms,
        success_rate=float(rows[-1]["charts/success_rate"]),
        planner_late_fraction=sum(int(r.get("planner/late") or 0) for r in measured) / items if items else 0.0,
    )


def combine(runs: list[TrainFigures]) -> TrainFigures:
    """One method's figures over several runs: FPS as all frames over all time, means weighted
    by updates (calls per vector step by vector steps, i.e. by updates too)."""
    updates = sum(r.updates for r in runs)
    frames, seconds = sum(r.frames for r in runs), sum(r.seconds for r in runs)
    weighted = lambda key: sum(getattr(r, key) * r.updates for r in runs) / updates
    calls = [r.planner_calls_per_vector_step * r.updates for r in runs]
    latency = sum(r.planner_latency_ms * c for r, c in zip(runs, calls)) / sum(calls) if sum(calls) else 0.0
    return TrainFigures(
        fps=frames / seconds, updates=updates, frames=frames, seconds=seconds, collect_s=weighted("collect_s"),
        update_s=weighted("update_s"), planner_calls_per_vector_step=weighted("planner_calls_per_vector_step"),
        planner_items_per_vector_step=weighted("planner_items_per_vector_step"), planner_latency_ms=latency,
        success_rate=runs[-1].success_rate,
        planner_late_fraction=sum(r.planner_late_fraction * r.planner_items_per_vector_step * r.updates for r in runs)
        / max(sum(r.planner_items_per_vector_step * r.updates for r in runs), 1e-12),
    )


def rollout_fps(s: BenchSettings, method: str, planner_url: str | None) -> float:
    """Collection alone in this process: the trainer's Collector, fixed weights, no update."""
    from lgrl_trainer.rl.buffer import RolloutBuffer
    from lgrl_trainer.rl.rollout import Collector, CollectorSpec, PlannerSpec
    from lgrl_trainer.runs.train import build_model

    cfg = _train_config(s, method, Path("unused"), planner_url)
    torch.manual_seed(s.seed)
    model = build_model(cfg)
    planner = PlannerSpec(planner_url, "bench-rollout") if planner_url else None
    collector = Collector(model, CollectorSpec(method, cfg.subgoals, s.seed, model.layout, cfg.ppo.gamma, planner))
    buf = RolloutBuffer(s.rollout_len, s.num_envs, cfg.model.max_text_tokens, model.memory_size)
    try:
        collector.set_env_ids([s.env] * s.num_envs)
        collector.collect(buf)  # warm-up
        t0 = time.perf_counter()
        for _ in range(s.rollouts):
            collector.collect(buf)
        return s.rollouts * s.frames_per_update / (time.perf_counter() - t0)
    finally:
        collector.close()


class _Timed:
    """Adds the wall time of every call of `obj.name` to `self.s` (an instance attribute shadows
    the method; `undo` removes it)."""

    def __init__(self, obj, name: str) -> None:
        self.obj, self.name, self.s = obj, name, 0.0
        inner = getattr(obj, name)

        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return inner(*args, **kwargs)
            finally:
                self.s += time.perf_counter() - t0

        setattr(obj, name, timed)

    def undo(self) -> None:
        delattr(self.obj, self.name)


def component_times(s: BenchSettings, rollouts: int = 4, updates: int = 3) -> dict[str, float]:
    """Where the time of one update's frames goes, in this process (seconds per update, base):
    collection = Minigrid's env.step (observation included) + policy inference + the rest
    (EnvSlots, buffer writes, sampling); the PPO update = model forward + Adam + the rest
    (losses, backward, gradient clipping, minibatch gathering)."""
    from lgrl_trainer.rl.buffer import RolloutBuffer
    from lgrl_trainer.rl.ppo import PPO
    from lgrl_trainer.rl.rollout import Collector, CollectorSpec
    from lgrl_trainer.runs.train import build_model

    cfg = _train_config(s, "base", Path("unused"), None)
    torch.manual_seed(s.seed)
    model = build_model(cfg)
    collector = Collector(model, CollectorSpec("base", cfg.subgoals, s.seed, model.layout, cfg.ppo.gamma, None))
    buf = RolloutBuffer(s.rollout_len, s.num_envs, cfg.model.max_text_tokens, model.memory_size)
    try:
        collector.set_env_ids([s.env] * s.num_envs)
        collector.collect(buf)
        steps = [_Timed(env, "step") for env in collector.slots.envs]
        forward = _Timed(model, "forward")
        t0 = time.perf_counter()
        for _ in range(rollouts):
            collector.collect(buf)
        collect_s = (time.perf_counter() - t0) / rollouts
        env_s, policy_s = sum(t.s for t in steps) / rollouts, forward.s / rollouts
        for t in (*steps, forward):
            t.undo()
    finally:
        collector.close()
    ppo = PPO(model, cfg.ppo)
    ppo.update(buf)
    seq, adam = _Timed(model, "forward_sequence"), _Timed(ppo.optimizer, "step")
    t0 = time.perf_counter()
    for _ in range(updates):
        ppo.update(buf)
    update_s = (time.perf_counter() - t0) / updates
    seq_s, adam_s = seq.s / updates, adam.s / updates
    seq.undo(), adam.undo()
    return {
        "collect_s": collect_s, "collect_env_step_s": env_s, "collect_policy_s": policy_s,
        "collect_rest_s": collect_s - env_s - policy_s,
        "update_s": update_s, "update_model_forward_s": seq_s, "update_adam_s": adam_s,
        "update_rest_s": update_s - seq_s - adam_s,
    }


# -- the command ----------------------------------------------------------------------------------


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


def latency_order(latencies: tuple[float, ...], repeats: int) -> list[tuple[int, float]]:
    """(repeat, latency) runs in ABBA order: 0 50 300, then 300 50 0, then again."""
    return [(k, lat) for k in range(repeats) for lat in (latencies if k % 2 == 0 else latencies[::-1])]


def latency_figures(s: BenchSettings, work_dir: Path, planner_url: str) -> dict:
    """lgrl training FPS with each planner request delayed by each of `s.planner_latency_ms`."""
    from lgrl_trainer.tools.latency_proxy import LatencyProxy

    latencies = tuple(sorted(set(s.planner_latency_ms) | {0.0}))
    runs: dict[float, list[TrainFigures]] = {lat: [] for lat in latencies}
    proxies = {lat: LatencyProxy(planner_url, lat, work_dir / f"proxy-{lat:g}ms.log").start() for lat in latencies if lat > 0}
    try:
        for k, lat in latency_order(latencies, s.repeats):
            url = proxies[lat].url if lat > 0 else planner_url
            log.info("training lgrl with the planner +%g ms away, run %d of %d", lat, k + 1, s.repeats)
            runs[lat].append(train_fps(s, "lgrl", work_dir / f"run-lgrl-{lat:g}ms-{k}", url))
    finally:
        for proxy in proxies.values():
            proxy.stop()
    figures = {lat: combine(rs) for lat, rs in runs.items()}
    key = lambda lat: f"{lat:g}"
    loopback = figures[0.0].fps
    return {
        "lgrl_fps_at_latency": {key(lat): f.fps for lat, f in figures.items()},
        "lgrl_over_loopback_at_latency": {key(lat): f.fps / loopback for lat, f in figures.items()},
        "latency": {key(lat): asdict(f) for lat, f in figures.items()},
        "latency_runs": {key(lat): [asdict(r) for r in rs] for lat, rs in runs.items()},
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
