"""LGRL trainer worker.

The package is layered; a layer may import the layers below it, never one above
(tests/trainer/test_layout.py checks it from the modules' imports):

    tools/      the commands: eval, visualize, plot, bench, coverage, soak, the experiment drivers
    runs/       an agent's run: train, curriculum, checkpoints, logs, evaluation episodes
    rl/         the learner: settings, model, PPO, rollout buffers, vectorised envs, collectors
    grounding/  the world: WorldState, completion, rewards, subgoal tracker, scripted executor
    planning/   the planner: the Planner interface, in-process and HTTP planners, the service process

grounding and planning are both at the bottom and import nothing of each other. Each package's
docstring says what it owns. At the top level: `cli` (the `lgrl-trainer` command, whose
subcommands are modules of runs/ and tools/), `logging_setup` (the log format, which any layer may
use), and the `python -m` entry points kept at their old names: `lgrl_trainer.experiments`,
`lgrl_trainer.diagnosis`, `lgrl_trainer.llm_eval` and `lgrl_trainer.demo`.
"""
