#!/usr/bin/env bash
# Issue 17's learning check: UnlockPickup `lgrl`, seeds 1-3, 2M frames, with every planner request
# delayed by DELAY_MS (lgrl-trainer latency-proxy in front of a rule planner on loopback), against
# the loopback runs of results/convergence/unlockpickup/ (frames to 0.9 rolling success 1.08M-1.66M).
# Resumable: rerun the script and each run continues from its last checkpoint (--resume); a run
# already at its budget exits at once. Runs: runs/latency/unlockpickup-<DELAY_MS>ms/lgrl-s<seed>/
# (weights, not committed). Results: results/latency/ (log CSVs, curves, summary.json, summary.md).
set -euo pipefail
cd "$(dirname "$0")/.."
FRAMES=${FRAMES:-2000000}
SEEDS=${SEEDS:-1 2 3}
DELAY_MS=${DELAY_MS:-300}
PORT=${PORT:-8770}
PROXY_PORT=${PROXY_PORT:-8771}
NICE=${NICE:-10}
BIN=.venv/bin
RUNS=runs/latency/unlockpickup-${DELAY_MS}ms
OUT=results/latency
mkdir -p "$RUNS" "$OUT"

nice -n "$NICE" $BIN/lgrl-planner serve --host 127.0.0.1 --port "$PORT" --data-dir "$RUNS/planner-data" --log-level WARNING &
PLANNER=$!
nice -n "$NICE" $BIN/lgrl-trainer --log-level WARNING latency-proxy --upstream "http://127.0.0.1:$PORT" \
  --delay-ms "$DELAY_MS" --port "$PROXY_PORT" &
PROXY=$!
trap 'kill $PROXY $PLANNER 2>/dev/null || true' EXIT
for _ in $(seq 100); do curl -sf "http://127.0.0.1:$PROXY_PORT/readyz" >/dev/null && break; sleep 0.3; done

train() {  # seed
  local dir="$RUNS/lgrl-s$1" resume=()
  [ -f "$dir/checkpoint.pt" ] && resume=(--resume)
  [ -f "$dir/run.json" ] && [ ! -f "$dir/checkpoint.pt" ] && rm -f "$dir/run.json" "$dir/log.csv"
  nice -n "$NICE" $BIN/lgrl-trainer --log-level WARNING train --no-tensorboard --env MiniGrid-UnlockPickup-v0 \
    --method lgrl --frames "$FRAMES" --seed "$1" --planner-url "http://127.0.0.1:$PROXY_PORT" --run-dir "$dir" \
    "${resume[@]}" > "$dir.train.log" 2>&1
}
pids=()
for s in $SEEDS; do train "$s" & pids+=($!); done
for p in "${pids[@]}"; do wait "$p"; done

for s in $SEEDS; do cp "$RUNS/lgrl-s$s/log.csv" "$OUT/lgrl_${DELAY_MS}ms_seed$s.csv"; done
$BIN/python scripts/latency_summary.py --delay-ms "$DELAY_MS" --seeds "${SEEDS// /,}" --out "$OUT"
