#!/usr/bin/env bash
# Real-time chunking table (issue 28, docs/BENCHMARKS.md "Real-time chunking"): sim:push and sim:avoid,
# 3 training seeds, a plain policy and one trained with train.realtime.max_delay = 8, chunks of 20 (8 executed
# per cycle); each evaluated with 50 episodes per mode and delay. Usage: scripts/realtime_table.sh [OUT]
# (MANIFLOW_BIN: the binary, default target/release/maniflow), then scripts/realtime_table.py OUT/ev.
set -uo pipefail
B=$(realpath "${MANIFLOW_BIN:-target/release/maniflow}")
OUT=${1:-runs/realtime}
mkdir -p "$OUT/ev"
[[ -d "$OUT/push.zarr" ]] || $B demos --env sim:push --episodes 150 --out "$OUT/push.zarr"
[[ -d "$OUT/avoid.zarr" ]] || $B demos --env sim:avoid --episodes 150 --out "$OUT/avoid.zarr"
cd "$OUT"
for task in push avoid; do
  for seed in 0 1 2; do
    for kind in base rtc; do
      out=h20_${task}_${kind}_s${seed}
      extra=()
      [[ $kind == rtc ]] && extra=(--set train.realtime.max_delay=8)
      [[ -d $out ]] || $B train --config sim --set policy.horizon=20 --set policy.n_action_steps=8 --set train.epochs=120 \
        --set train.seed=$seed "${extra[@]}" --data $task.zarr --out $out > $out.log 2>&1
    done
    base=h20_${task}_base_s${seed}; rtc=h20_${task}_rtc_s${seed}
    ev() {
      local ck=$1 mode=$2 d=$3 st=$4 tag=$5
      local f=ev/${task}_s${seed}_${tag}_${mode}_${d}_${st}.json
      [[ -f $f ]] || $B eval --checkpoint $ck --env sim:$task --episodes 50 --steps $st --execution $mode --delay $d --out $f 2>/dev/null | tail -1
    }
    ev $base sync 0 1 base; ev $base sync 0 10 base; ev $rtc sync 0 1 rtc
    for d in 2 4 8; do
      ev $base sync $d 1 base
      ev $base async $d 1 base
      ev $base async $d 10 base
      ev $base rtc-guided $d 10 base
      ev $rtc async $d 1 rtc
      ev $rtc rtc-trained $d 1 rtc
    done
  done
done
python3 "$(dirname "$(realpath "$0")")/realtime_table.py" ev
