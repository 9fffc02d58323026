"""`python -m lgrl_trainer.diagnosis` (the transfer problem's diagnostic runs) keeps the name that the Makefile, the docs and
running jobs use. The code lives in lgrl_trainer.tools.diagnosis; this package only holds the entry point
(`__main__`), so that the command line stays as it was."""
