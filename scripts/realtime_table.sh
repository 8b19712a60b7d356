#!/usr/bin/env bash
# Real-time chunking table (issue 28, docs/notes/realtime.md "Real-time chunking"): per task, a
# plain policy (`base`) and one trained with train.realtime (`rtc`), each evaluated with 50
# episodes per execution mode and delay.
#   sim:push : policy.horizon 20, 8 actions per cycle, 120 epochs, max_delay 8, delays 2 4 8,
#              seeds 0 1 2
#   sim:avoid: policy.horizon 16, 8 actions per cycle, 40 epochs (the preset's; its windows are
#              4 times push's), max_delay 7, delays 4 7, seeds 0 1 2 (its
#              demonstrations last exactly 20 steps: chunks of 20 cover a whole episode and the
#              policy cannot tell where in it it is)
#   push-varied: sim:push from 150 demonstrations whose expert actions drift (`demos
#              --action-noise 0.02`, an Ornstein-Uhlenbeck drift with lag-one correlation 0.9,
#              executed and recorded), so that the committed prefix carries what the observation
#              does not; otherwise as push, EPOCHS_VARIED epochs (default 30)
# TASKS selects which (default: push avoid push-varied).
# Usage: scripts/realtime_table.sh [OUT] (MANIFLOW_BIN: the binary, default
# target/release/maniflow); the tables: scripts/realtime_table.py OUT/ev_push, OUT/ev_avoid.
set -uo pipefail
B=$(realpath "${MANIFLOW_BIN:-target/release/maniflow}")
TABLE=$(dirname "$(realpath "$0")")/realtime_table.py
OUT=${1:-runs/realtime}
mkdir -p "$OUT"
cd "$OUT"
TASKS=${TASKS:-push avoid push-varied}
for task in push avoid; do
  [[ " $TASKS " == *" $task "* ]] || continue
  [[ -d $task.zarr ]] || $B demos --env sim:$task --episodes 150 --out $task.zarr
done
[[ -d push-varied.zarr || " $TASKS " != *" push-varied "* ]] \
  || $B demos --env sim:push --episodes 150 --action-noise 0.02 --out push-varied.zarr

# run TASK ENV HORIZON EPOCHS MAX_DELAY "DELAYS" "SEEDS" (demonstrations: TASK.zarr)
run() {
  local task=$1 env=$2 horizon=$3 epochs=$4 max_delay=$5 delays=$6 seeds=$7
  [[ " $TASKS " == *" $task "* ]] || return 0
  mkdir -p ev_$task
  for seed in $seeds; do
    for kind in base rtc; do
      local out=h${horizon}_${task}_${kind}_s${seed} extra=()
      [[ $kind == rtc ]] && extra=(--set train.realtime.max_delay=$max_delay)
      [[ -d $out ]] || $B train --config sim --set policy.horizon=$horizon --set policy.n_action_steps=8 \
        --set train.epochs=$epochs --set train.seed=$seed "${extra[@]}" --data $task.zarr --out $out > $out.log 2>&1
    done
    local base=h${horizon}_${task}_base_s${seed} rtc=h${horizon}_${task}_rtc_s${seed}
    ev() {
      local ck=$1 mode=$2 d=$3 st=$4 tag=$5
      local f=ev_$task/${task}_s${seed}_${tag}_${mode}_${d}_${st}.json
      [[ -f $f ]] || $B eval --checkpoint $ck --env $env --episodes 50 --steps $st --execution $mode --delay $d --out $f 2>/dev/null | tail -1
    }
    ev $base sync 0 1 base; ev $base sync 0 10 base; ev $rtc sync 0 1 rtc
    for d in $delays; do
      ev $base sync $d 1 base
      ev $base async $d 1 base
      ev $base async $d 10 base
      ev $base rtc-guided $d 10 base
      ev $rtc async $d 1 rtc
      ev $rtc rtc-trained $d 1 rtc
    done
  done
  python3 "$TABLE" ev_$task
  $B plot bars --input ev_$task/table_chart.json --out ev_$task/table.png >&2
}
run push sim:push 20 120 8 "2 4 8" "0 1 2"
run avoid sim:avoid 16 40 7 "4 7" "0 1 2"
run push-varied sim:push 20 "${EPOCHS_VARIED:-30}" 8 "2 4 8" "${SEEDS_VARIED:-0 1 2}"
