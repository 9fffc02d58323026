"""RL: the learner, subgoal-conditioned recurrent PPO.

Owns: a run's settings (`config`: model sizes, PPO, TrainConfig, the methods and the env short
names); the policy's token row (`text_layout`); the actor-critic (`model`); rollout storage and GAE
(`buffer`); the PPO update (`ppo`); many envs stepped in one loop with their trackers and the
planner (`vec_env`, with `slot_planning` for subgoals off the critical path); rollout collection,
inline or in a subprocess (`rollout`).

May import: grounding, planning and lgrl_trainer.logging_setup; never runs or tools.
tests/trainer/test_layout.py checks the rule.
"""
