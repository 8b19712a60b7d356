#!/usr/bin/env bash
# Reproduces the MetaWorld table of docs/BENCHMARKS.md: for each task, 10 scripted-expert
# demonstrations, ManiFlow trained with configs/metaworld_cpu.toml, 20 evaluation episodes at
# 1 and 10 Euler steps through the openpi server. Needs scripts/setup_python.sh first.
# Usage: scripts/metaworld_table.sh [OUT_DIR] [TASK...]
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUT="${1:-$ROOT/runs/metaworld}"
shift || true
TASKS=("$@")
[[ ${#TASKS[@]} -gt 0 ]] || TASKS=(reach button-press drawer-open door-open push)
BIN="${MANIFLOW_BIN:-$ROOT/target/release/maniflow}"
[[ -x "$BIN" ]] || cargo build --release -p maniflow-cli
mkdir -p "$OUT"
for task in "${TASKS[@]}"; do
  dir="$OUT/$task"
  mkdir -p "$dir"
  start=$(date +%s)
  [[ -d "$dir/demos.zarr" ]] || "$BIN" demos --env "metaworld:$task" --episodes 10 --seed 0 --out "$dir/demos.zarr"
  t_demo=$(( $(date +%s) - start ))
  resume=(); [[ -f "$dir/run/checkpoints/LATEST" ]] && resume=(--resume)
  "$BIN" train --config metaworld_cpu --data "$dir/demos.zarr" --out "$dir/run" "${resume[@]}"
  t_train=$(( $(date +%s) - start - t_demo ))
  for steps in 1 10; do
    "$BIN" eval --checkpoint "$dir/run" --env "metaworld:$task" --episodes 20 --seed 1000 --steps "$steps" --out "$dir/eval_steps$steps.json"
  done
  t_all=$(( $(date +%s) - start ))
  echo "{\"task\": \"$task\", \"demo_s\": $t_demo, \"train_s\": $t_train, \"total_s\": $t_all}" > "$dir/timing.json"
  echo "== $task: demos ${t_demo}s, training ${t_train}s, total ${t_all}s"
done
