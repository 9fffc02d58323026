# LGRL: planner service + trainer workers. Quick start: `make demo`, then `make test`.
PYTHON ?= python3.11
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: install demo test bench clean

$(STAMP): shared/pyproject.toml services/planner/pyproject.toml services/trainer/pyproject.toml requirements-dev.txt
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need $(PYTHON) on PATH (or make PYTHON=python3)"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e shared -e services/planner -e services/trainer -r requirements-dev.txt
	touch $(STAMP)

install: $(STAMP)

demo: install
	$(BIN)/python -m lgrl_trainer.demo

test: install
	$(BIN)/pytest -q tests

clean:
	rm -rf $(VENV) .pytest_cache
