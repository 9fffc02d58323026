#!/usr/bin/env bash
# Issue 18's deliverable 5: `lgrl` against `base` on two families the planner did not know before
# (MultiRoom-N4-S5 and FourRooms), in-process rule planner (full view), same seed and budget.
# Resumable: rerun and each run continues from its last checkpoint (--resume); runs one after the
# other (each uses both cores: collector + learner). Weights stay in runs/new_family/ (not
# committed); results/new_family/ gets each run's log.csv and the curves (lgrl-trainer plot).
set -euo pipefail
cd "$(dirname "$0")/.."
FRAMES=${FRAMES:-1000000}
SEED=${SEED:-1}
BIN=.venv/bin
RUNS=runs/new_family
OUT=results/new_family
mkdir -p "$RUNS" "$OUT"

train() {  # env method
  local dir="$RUNS/$1/$2" resume=()
  [ -f "$dir/run.json" ] && resume=(--resume)
  $BIN/lgrl-trainer --log-level WARNING train --env "$1" --method "$2" \
    --frames "$FRAMES" --seed "$SEED" --run-dir "$dir" --no-tensorboard "${resume[@]}"
  mkdir -p "$OUT/$1"
  cp "$dir/log.csv" "$OUT/$1/$2-s$SEED.csv"
}
for env in MiniGrid-MultiRoom-N4-S5-v0 MiniGrid-FourRooms-v0; do
  for method in base lgrl; do train "$env" "$method"; done
done
for env in MiniGrid-MultiRoom-N4-S5-v0 MiniGrid-FourRooms-v0; do
  for metric in charts/return charts/success_rate; do
    name=$(basename "$metric")
    $BIN/lgrl-trainer plot --runs base="$OUT/$env/base-s$SEED.csv" --runs lgrl="$OUT/$env/lgrl-s$SEED.csv" \
      --metric "$metric" --title "$env ($name, seed $SEED, $FRAMES frames)" --out "$OUT/$env/$name.png"
  done
done
