# LGRL: planner service + trainer workers. Quick start: `make demo`, then `make test`.
PYTHON ?= python3.11
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: install browser stores demo test bench bench-planner bench-trainer load-test docs-img scripted-eval clean

$(STAMP): shared/pyproject.toml services/planner/pyproject.toml services/trainer/pyproject.toml requirements-dev.txt
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need $(PYTHON) on PATH (or make PYTHON=python3)"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e shared -e services/planner -e services/trainer -r requirements-dev.txt
	touch $(STAMP)

install: $(STAMP)

# Debian's Chromium for the trace viewer's browser test (the test also tries this itself).
browser:
	@test -x /usr/bin/chromium || { command -v apt-get >/dev/null && apt-get update -q && \
	  DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium chromium-driver; } || \
	  echo "chromium not installed: the browser test will try again, else skip with the reason"

# Debian's redis-server and PostgreSQL for the shared-store tests (tests/planner/test_shared_stores.py
# starts its own servers on loopback from these binaries; without them it skips with the reason).
stores:
	@{ command -v redis-server >/dev/null 2>&1 && ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1; } || \
	  { command -v apt-get >/dev/null && apt-get update -q && \
	    DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends redis-server postgresql; } || \
	  echo "redis-server or postgresql not installed: the shared-store tests will skip with the reason"

demo: install
	$(BIN)/python -m lgrl_trainer.demo

test: install browser stores
	$(BIN)/pytest -q tests

bench: bench-planner bench-trainer

bench-planner: install
	$(BIN)/lgrl-planner bench

bench-trainer: install
	$(BIN)/lgrl-trainer bench --env MiniGrid-UnlockPickup-v0 --json results/bench/unlockpickup.json

# Issue 8's load test: 4 trainers + a load generator on one planner for 5 min (after a ~1-3 min prefill).
load-test: install
	$(BIN)/lgrl-trainer soak --duration 300 --workers 4 --clients 16 --json results/reliability/load.json

# The scripted (planner-only) evaluation of the grounding issue: 1000 seeds, full and partial.
SCRIPTED_ENVS := MiniGrid-GoToDoor-8x8-v0,MiniGrid-GoToObject-8x8-N2-v0,BabyAI-GoToObj-v0,MiniGrid-KeyCorridorS3R1-v0,MiniGrid-KeyCorridorS3R2-v0,MiniGrid-KeyCorridorS3R3-v0,MiniGrid-KeyCorridorS4R3-v0,MiniGrid-KeyCorridorS5R3-v0,MiniGrid-KeyCorridorS6R3-v0,MiniGrid-UnlockPickup-v0,MiniGrid-BlockedUnlockPickup-v0,MiniGrid-DoorKey-8x8-v0,MiniGrid-Unlock-v0
scripted-eval: install
	for o in full partial; do \
	  $(BIN)/lgrl-trainer --log-level WARNING eval --env $(SCRIPTED_ENVS) --episodes 1000 --seed 0 \
	    --agent scripted --observability $$o --json results/scripted_eval/$$o.json > results/scripted_eval/$$o.txt || exit 1; \
	done

docs-img: install
	$(BIN)/python scripts/make_screenshot.py --out docs/img/trace-viewer.png
	$(BIN)/lgrl-trainer visualize --agent scripted --env KeyCorridorS3R3 --seed 3 --require-success --out docs/img/keycorridor.gif

clean:
	rm -rf $(VENV) .pytest_cache

# The paper's experiments (issue 6). Resumable: rerun to continue. Budgets: results/<exp>/README.md.
EXP := $(BIN)/python -m lgrl_trainer.experiments
.PHONY: exp-keycorridor exp-convergence exp-robustness exp-robustness-unlockpickup exp-table experiments unlockpickup-frames
exp-keycorridor: install   # <= 4 x 10M frames + 32,000 eval episodes (Table 2 and retention)
	$(EXP) keycorridor
exp-convergence: install   # 2 tasks x 4 methods x 3 seeds x 2M = 48M frames + 24,000 mixed eval episodes
	$(EXP) convergence
exp-robustness: exp-keycorridor   # 4 x 1000 episodes on KeyCorridorS3R3
	$(EXP) robustness
# The same on UnlockPickup with the agent of `make unlockpickup-frames` (runs/unlockpickup/lgrl).
exp-robustness-unlockpickup: install   # 4 x 1000 episodes on UnlockPickup
	$(EXP) robustness --checkpoint runs/unlockpickup/lgrl --env UnlockPickup
exp-table: install
	$(EXP) table
experiments: exp-keycorridor exp-robustness exp-convergence

# Issue 4's check: frames to 0.9 success on UnlockPickup, lgrl vs base, 2M frames each (resumable).
unlockpickup-frames: install
	scripts/unlockpickup_frames_to_09.sh
