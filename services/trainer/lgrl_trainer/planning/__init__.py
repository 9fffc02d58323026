"""Planning: how the trainer gets its subgoals from a planner.

Owns: the one interface the trainer's loops use (`interface.Planner`) and its two implementations,
the rule planner in-process (`local_planner`) and the planner service's HTTP client
(`planner_client`); planner batches sent off the caller's thread (`async_planning`); `lgrl-planner
serve` as a subprocess, for the demo, the benches and the experiments (`planner_process`).

May import: nothing else of lgrl_trainer (lgrl_shared, lgrl_planner and the third-party packages
only). It is a bottom layer beside grounding. tests/trainer/test_layout.py checks the rule.
"""
