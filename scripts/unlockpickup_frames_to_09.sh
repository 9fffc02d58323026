#!/usr/bin/env bash
# Issue 4's check: frames to 0.9 rolling success on MiniGrid-UnlockPickup-v0, `lgrl` (rule planner
# over HTTP) against `base`, same seed and budget. Resumable: rerun the script and each run
# continues from its last checkpoint (--resume). Outputs: runs/unlockpickup/<method>/ (weights,
# not committed) and results/unlockpickup/ (CSV logs, summary JSON).
set -euo pipefail
cd "$(dirname "$0")/.."
FRAMES=${FRAMES:-2000000}
SEED=${SEED:-1}
PORT=${PORT:-8765}
BIN=.venv/bin
RUNS=runs/unlockpickup
OUT=results/unlockpickup
mkdir -p "$RUNS" "$OUT"

$BIN/lgrl-planner serve --host 127.0.0.1 --port "$PORT" --data-dir "$RUNS/planner-data" --log-level WARNING &
PLANNER=$!
trap 'kill $PLANNER 2>/dev/null || true' EXIT
for _ in $(seq 50); do curl -sf "http://127.0.0.1:$PORT/readyz" >/dev/null && break; sleep 0.2; done

train() {  # method
  local dir="$RUNS/$1" resume=()
  [ -f "$dir/run.json" ] && resume=(--resume)
  $BIN/lgrl-trainer --log-level WARNING train --env MiniGrid-UnlockPickup-v0 --method "$1" \
    --frames "$FRAMES" --seed "$SEED" --planner-url "http://127.0.0.1:$PORT" --run-dir "$dir" "${resume[@]}"
}
train base & B=$!
train lgrl & L=$!
wait $B; wait $L
$BIN/python scripts/frames_to_success.py --threshold 0.9 --out "$OUT/summary.json" \
  base="$RUNS/base" lgrl="$RUNS/lgrl"
for m in base lgrl; do cp "$RUNS/$m/log.csv" "$OUT/$m.csv" 2>/dev/null || cp "$RUNS/$m"/*.csv "$OUT/$m.csv"; done
