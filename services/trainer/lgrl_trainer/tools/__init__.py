"""Tools: the commands built on the layers below.

Owns: `lgrl-trainer eval` (`evaluate`), `visualize`, `plot`, `bench`, `coverage`, `latency-proxy`
(`latency_proxy`) and `soak` (the `soak` package); the experiment drivers (the `experiments`
package, the tuned protocol `transfer`, `diagnosis`, and `ray_tasks`, which runs their trainings
and evaluations as Ray tasks); the local LLM's measurements (`llm_eval`); `make demo` (`demo`).

May import: every layer (grounding, planning, rl, runs), lgrl_trainer.logging_setup and each other.
Nothing below imports tools. tests/trainer/test_layout.py checks the rule.
"""
