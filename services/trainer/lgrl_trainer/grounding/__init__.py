"""Grounding: the trainer's side of the world, what the planner reads and the agent acts in.

Owns: the WorldState of a live Minigrid env, full or partial (`world`), and the trainer's fast
observation (`observation`); when a subgoal is done (`completion`); the start locations missions
name (`locations`); the up-front check that the planner reads an env's missions (`missions`); the
reward schemes (`rewards`); the per-env subgoal tracker (`tracker`); the scripted shortest-path
executor (`executor`).

May import: nothing else of lgrl_trainer (lgrl_shared and the third-party packages only). It is a
bottom layer: rl, runs and tools build on it. tests/trainer/test_layout.py checks the rule.
"""
