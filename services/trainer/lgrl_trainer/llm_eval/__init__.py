"""`python -m lgrl_trainer.llm_eval` (the local LLM's measurements) keeps the name that the Makefile, the docs and
running jobs use. The code lives in lgrl_trainer.tools.llm_eval; this package only holds the entry point
(`__main__`), so that the command line stays as it was."""
