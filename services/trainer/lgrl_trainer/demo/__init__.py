"""`python -m lgrl_trainer.demo` (`make demo`) keeps the name that the Makefile, the docs and
running jobs use. The code lives in lgrl_trainer.tools.demo; this package only holds the entry point
(`__main__`), so that the command line stays as it was."""
