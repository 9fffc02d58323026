#!/usr/bin/env bash
# Issue 4's check: frames to 0.9 rolling success on MiniGrid-UnlockPickup-v0, `lgrl` (rule planner
# over HTTP) against `base`, same seed and budget. Resumable: rerun the script and each run
# continues from its last checkpoint (--resume). Outputs: the lgrl agent, published as
# results/agents/unlockpickup/lgrl-s<seed>/ (its checkpoint slimmed of the optimizer once done),
# base in runs/unlockpickup/base/ (not committed), results/unlockpickup/ (CSV logs, summary JSON).
set -euo pipefail
cd "$(dirname "$0")/.."
FRAMES=${FRAMES:-2000000}
SEED=${SEED:-1}
PORT=${PORT:-8765}
BIN=.venv/bin
RUNS=runs/unlockpickup
OUT=results/unlockpickup
AGENT=results/agents/unlockpickup/lgrl-s$SEED
mkdir -p "$RUNS" "$OUT" "$(dirname "$AGENT")"

$BIN/lgrl-planner serve --host 127.0.0.1 --port "$PORT" --data-dir "$RUNS/planner-data" --log-level WARNING &
PLANNER=$!
trap 'kill $PLANNER 2>/dev/null || true' EXIT
for _ in $(seq 50); do curl -sf "http://127.0.0.1:$PORT/readyz" >/dev/null && break; sleep 0.2; done

published() {  # run-dir: its checkpoint has no optimizer, so it is done and cannot be resumed
  $BIN/python -c "import sys, torch; sys.exit('optimizer' in torch.load(sys.argv[1], map_location='cpu', weights_only=False))" \
    "$1/checkpoint.pt" 2>/dev/null
}
train() {  # method run-dir
  local dir="$2" resume=()
  published "$dir" && return 0
  [ -f "$dir/run.json" ] && resume=(--resume)
  $BIN/lgrl-trainer --log-level WARNING train --env MiniGrid-UnlockPickup-v0 --method "$1" \
    --frames "$FRAMES" --seed "$SEED" --planner-url "http://127.0.0.1:$PORT" --run-dir "$dir" --no-tensorboard "${resume[@]}"
}
train base "$RUNS/base" & B=$!
train lgrl "$AGENT" & L=$!
wait $B; wait $L
$BIN/python scripts/frames_to_success.py --threshold 0.9 --out "$OUT/summary.json" \
  base="$RUNS/base" lgrl="$AGENT"
cp "$RUNS/base/log.csv" "$OUT/base.csv"
cp "$AGENT/log.csv" "$OUT/lgrl.csv"
$BIN/python -c "import sys; from pathlib import Path; from lgrl_trainer.tools.transfer import slim_checkpoint; slim_checkpoint(Path(sys.argv[1]))" "$AGENT"
