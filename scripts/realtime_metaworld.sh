#!/usr/bin/env bash
# Real-time chunking on MetaWorld (issue 28, docs/notes/realtime.md "Real-time chunking"): per task,
# 10 scripted demonstrations (seeds 0..9), a plain policy (`base`) and one trained with
# train.realtime (`rtc`, max_delay 8), both `metaworld_cpu` with ManiFlow's objective
# (velocity, so that rtc-guided applies), chunks of 20 (19 from the observation on, 8 per
# cycle, so that a delay of 8 fits), EPOCHS epochs, one training seed; each evaluated on 20
# episodes (seeds 1000-1019, the protocol's) per execution mode and delay.
# Usage: scripts/realtime_metaworld.sh [OUT] [TASK...] (default: button-press drawer-open)
# Env: MANIFLOW_BIN (default target/release/maniflow), EPOCHS (default 60), MANIFLOW_PYTHON.
# The table: python3 scripts/realtime_table.py OUT/ev_TASK
set -uo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
B=$(realpath "${MANIFLOW_BIN:-$ROOT/target/release/maniflow}")
OUT=${1:-runs/realtime_metaworld}
shift || true
TASKS=("$@")
[[ ${#TASKS[@]} -gt 0 ]] || TASKS=(button-press drawer-open)
EPOCHS=${EPOCHS:-60}
[[ -n "${MANIFLOW_PYTHON:-}" || -x "$ROOT/.venv-metaworld/bin/python" ]] || "$ROOT/scripts/setup_python.sh"
export MANIFLOW_PYTHON=${MANIFLOW_PYTHON:-$ROOT/.venv-metaworld/bin/python}
mkdir -p "$OUT"
cd "$OUT"
for task in "${TASKS[@]}"; do
  [[ -d $task.zarr ]] || $B demos --env metaworld:$task --episodes 10 --seed 0 --out $task.zarr
  for kind in base rtc; do
    out=${task}_${kind}_s0 extra=()
    [[ $kind == rtc ]] && extra=(--set train.realtime.max_delay=8)
    [[ -d $out ]] || $B train --config metaworld_cpu --set 'objective.kind="maniflow"' \
      --set 'objective.prediction="velocity"' --set policy.horizon=20 --set policy.n_action_steps=8 \
      --set train.epochs=$EPOCHS "${extra[@]}" --data $task.zarr --out $out > $out.log 2>&1
  done
done
for task in "${TASKS[@]}"; do
  mkdir -p ev_$task
  base=${task}_base_s0 rtc=${task}_rtc_s0
  ev() {
    local ck=$1 mode=$2 d=$3 st=$4 tag=$5
    local f=ev_$task/${task}_s0_${tag}_${mode}_${d}_${st}.json
    [[ -f $f ]] || $B eval --checkpoint $ck --env metaworld:$task --episodes 20 --seed 1000 --steps $st \
      --execution $mode --delay $d --out $f 2>/dev/null | tail -1
  }
  ev $base sync 0 1 base; ev $base sync 0 10 base; ev $rtc sync 0 1 rtc
  for d in 2 4 8; do
    ev $base async $d 1 base
    ev $rtc rtc-trained $d 1 rtc
    ev $rtc async $d 1 rtc
    ev $base async $d 10 base
    ev $base rtc-guided $d 10 base
  done
  python3 "$ROOT/scripts/realtime_table.py" ev_$task
  $B plot bars --input ev_$task/table_chart.json --out ev_$task/table.png >&2
done
