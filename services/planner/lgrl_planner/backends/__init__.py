"""Planner backends behind one small interface (base.Backend).

- rule_backend: the rule-based planner (rule.py), the default and the last fallback;
- openai_compat + presets: one chat-completions client for DeepSeek, OpenAI and any
  OpenAI-compatible server;
- noisy: `noisy-rule`, the rule plan with seeded LLM-like errors (a simulation);
- dialogue: the question, the parse and the one re-ask shared by the text backends;
- chain: the configured backends in order, with fallback, and `build_chain(settings)`.
"""
