"""The paper's experiments as resumable commands (issue 6): one command per experiment.

    python -m lgrl_trainer.experiments keycorridor [--frames 10000000] [--episodes 1000]
    python -m lgrl_trainer.experiments convergence [--frames 2000000] [--seeds 1,2,3]
    python -m lgrl_trainer.experiments robustness  [--error-rates 0,0.1,0.2,0.4] [--episodes 1000]
    python -m lgrl_trainer.experiments table       (re-render results/keycorridor/table.md)

Every command is resumable: rerun it and each unfinished training run continues from its last
checkpoint (`lgrl-trainer train --resume`), finished runs are skipped (a `done.json` beside the
checkpoint, written when `train` exits 0 with at least the requested budget), and evaluations
whose JSON exists are skipped. Each command starts its own `lgrl-planner serve` on loopback (a
free port, data under the runs dir) and stops it at the end. Weights and logs of the runs live
under `runs/<experiment>/` (not committed); what is published goes to `results/<experiment>/`.
`--publish-only` (keycorridor, convergence) publishes the runs as they stand, finished or not,
without training or evaluating: interim results of an experiment that runs for days.

Trainings and evaluations run as Ray tasks (lgrl_trainer.tools.ray_tasks): a local Ray instance, or a
running cluster with `--ray-address ADDRESS` (then `--planner-url` names a planner the cluster's
hosts reach). Results land in the same places either way.

`--small` shrinks everything (a few thousand frames, 10 episodes, small rollouts) and, unless
told otherwise, writes under `runs/small/`: the plumbing test, never a result.

The code, one module per experiment over the shared driver:
- `settings`: the fixed figures (envs, budgets, the paper's Table 2) and one invocation's Settings;
- `tasks`: the planner an experiment starts, TrainRun and EvalBatch (each decides from its files
  whether it is done);
- `publish`: what every experiment writes at its end (logs, curves, status.json);
- `keycorridor`, `transfer`, `convergence`, `robustness`: the experiments, tables included;
- `command`: the command line (`python -m lgrl_trainer.experiments` runs its `main`).
"""
