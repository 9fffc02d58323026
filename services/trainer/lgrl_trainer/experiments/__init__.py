"""`python -m lgrl_trainer.experiments` (the paper's experiments) keeps the name that the Makefile, the docs and
running jobs use. The code lives in lgrl_trainer.tools.experiments.command; this package only holds the entry point
(`__main__`), so that the command line stays as it was."""
