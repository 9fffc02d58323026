"""Runs: an agent's run from start to end.

Owns: `lgrl-trainer train` and its loop (`train`); the curriculum (`curriculum`); run directories and
checkpoints (`checkpoint`); per-update logs (`run_log`) and the live progress bars of train and eval
(`progress`); the checks of the command line that find a user's mistake before any work starts
(`usage`); one evaluation episode, agent, tracker and planner in lockstep (`episodes`); a trained
policy as the agent of such episodes (`policy_agent`).

May import: grounding, planning, rl and lgrl_trainer.logging_setup; never tools.
tests/trainer/test_layout.py checks the rule.
"""
