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

The code: `settings` (BenchSettings, TrainFigures), `envs` (raw env stepping), `memory` (peak
resident memory of the trainer's processes), `training` (training, rollout and component
figures), `latency` (lgrl behind the delaying proxy), `command` (the command line, the whole run
and its summary).
"""

from lgrl_trainer.tools.bench.command import add_arguments, run

__all__ = ["add_arguments", "run"]
