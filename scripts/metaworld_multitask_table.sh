#!/usr/bin/env bash
# Reproduces the MetaWorld multi-task table of docs/notes/language.md (issue 8): 10 expert demos per
# task (seeds 0-9, each dataset carrying its instruction, the task name), one language-conditioned
# policy on all tasks (configs/metaworld_cpu_multitask.toml, 20 epochs over all the data) against
# one `metaworld_cpu` policy per task with the same total number of steps (20 epochs each), every
# final checkpoint evaluated on 20 episodes per task (seeds 1000-1019) at 10 and 1 Euler steps.
# Needs scripts/setup_python.sh (run here if the venv is missing) and the text encoder (installed
# here if missing).
#
# Usage: scripts/metaworld_multitask_table.sh [OUT_DIR] [TASK...]
# Env:   EPOCHS=20  MANIFLOW_BIN=...  PARALLEL=1 (train the multi-task and the single-task runs
#        side by side: each keeps about one core busy)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUT="${1:-$ROOT/runs/metaworld_multitask}"
shift || true
TASKS=("$@")
[[ ${#TASKS[@]} -gt 0 ]] || TASKS=(button-press button-press-topdown door-open drawer-close drawer-open
                                  handle-press plate-slide reach window-open hammer)
EPOCHS="${EPOCHS:-20}"
PARALLEL="${PARALLEL:-1}"
BIN="${MANIFLOW_BIN:-$ROOT/target/release/maniflow}"
[[ -x "$BIN" ]] || (cd "$ROOT" && cargo build --release -p maniflow-cli)
[[ -x "$ROOT/.venv-metaworld/bin/python" ]] || "$ROOT/scripts/setup_python.sh"
"$BIN" text-encode --encoder all-MiniLM-L6-v2 --text "check" --out "$(mktemp -d)/check.safetensors" \
  > /dev/null 2>&1 || "$BIN" text-encoder install
cd "$ROOT"
mkdir -p "$OUT/demos" "$OUT/single"
data=(); envs=()
for task in "${TASKS[@]}"; do
  [[ -d "$OUT/demos/$task.zarr" ]] || "$BIN" demos --env "metaworld:$task" --episodes 10 --seed 0 \
    --out "$OUT/demos/$task.zarr"
  data+=(--data "$OUT/demos/$task.zarr"); envs+=(--env "metaworld:$task")
done

multi() {
  local start; start=$(date +%s)
  [[ -f "$OUT/multi/checkpoints/LATEST" ]] || "$BIN" train --config metaworld_cpu_multitask \
    --set "train.epochs=$EPOCHS" "${data[@]}" --out "$OUT/multi"
  echo "{\"train_s\": $(( $(date +%s) - start ))}" > "$OUT/multi_timing.json"
  for steps in 10 1; do
    "$BIN" eval --checkpoint "$OUT/multi" "${envs[@]}" --episodes 20 --seed 1000 --steps "$steps" \
      --out "$OUT/multi_eval_steps$steps.json"
  done
}

single() {
  for task in "${TASKS[@]}"; do
    local start; start=$(date +%s)
    # ManiFlow's objective, as the multi-task config's (`metaworld_cpu`'s own is the clean-chunk
    # flow target since issue 12).
    [[ -f "$OUT/single/$task/checkpoints/LATEST" ]] || "$BIN" train --config metaworld_cpu \
      --set 'objective.kind="maniflow"' --set "train.epochs=$EPOCHS" --data "$OUT/demos/$task.zarr" \
      --out "$OUT/single/$task"
    echo "{\"train_s\": $(( $(date +%s) - start ))}" > "$OUT/single/${task}_timing.json"
    for steps in 10 1; do
      "$BIN" eval --checkpoint "$OUT/single/$task" --env "metaworld:$task" --episodes 20 --seed 1000 \
        --steps "$steps" --out "$OUT/single/${task}_steps$steps.json"
    done
  done
}

if [[ "$PARALLEL" == 1 ]]; then
  multi > "$OUT/multi.log" 2>&1 &
  single > "$OUT/single.log" 2>&1
  wait
else
  multi
  single
fi

# One Markdown table (OUT/table.md, also printed): per task, single-task and multi-task success at
# 10 and 1 steps, and the paper's multi-task 3D ManiFlow number (48-task table, 10 demos per
# task); its bar chart with the 95% intervals in OUT/table.png.
python3 - "$OUT" "${TASKS[@]}" <<'EOF'
import json, sys
from pathlib import Path
out, tasks = Path(sys.argv[1]), sys.argv[2:]
paper = {"button-press": "100 ± 0", "button-press-topdown": "100 ± 0", "door-open": "100 ± 0",
         "drawer-close": "100 ± 0", "drawer-open": "100 ± 0", "handle-press": "100 ± 0",
         "plate-slide": "100 ± 0", "reach": "58 ± 19", "window-open": "97 ± 2", "hammer": "42 ± 24"}
multi = {s: {t["env"].split(":", 1)[1]: t for t in json.loads((out / f"multi_eval_steps{s}.json").read_text())["tasks"]}
         for s in (10, 1)}
def pct(r): return f"{100 * r['success_rate']:.0f}"
md = ["| task | single-task, 10 steps | multi-task, 10 steps | single-task, 1 step | multi-task, 1 step | paper, multi-task |",
      "|---|---|---|---|---|---|"]
rows = {"single": {10: [], 1: []}, "multi": {10: [], 1: []}}
bars = []
for t in tasks:
    single = {s: json.loads((out / "single" / f"{t}_steps{s}.json").read_text()) for s in (10, 1)}
    for s in (10, 1):
        rows["single"][s].append(single[s]["success_rate"]); rows["multi"][s].append(multi[s][t]["success_rate"])
    md.append(f"| {t} | {pct(single[10])} | {pct(multi[10][t])} | {pct(single[1])} | {pct(multi[1][t])} | {paper.get(t, 'n/a')} |")
    for kind in ("single", "multi"):
        for s in (10, 1):
            rep = single[s] if kind == "single" else multi[s][t]
            lo, hi = rep["success_ci95"]
            bars.append(dict(group=t, series=f"{kind}, {s} step{'s' if s > 1 else ''}",
                             value=rep["success_rate"], lo=lo, hi=hi))
mean = lambda xs: f"{100 * sum(xs) / len(xs):.1f}"
md.append(f"| **mean** | {mean(rows['single'][10])} | {mean(rows['multi'][10])} | {mean(rows['single'][1])} | {mean(rows['multi'][1])} | |")
(out / "table.md").write_text("\n".join(md) + "\n")
print("\n".join(md))
chart = dict(title="MetaWorld: single-task against multi-task policies, 95% interval", y_label="success",
             percent=True, bars=bars)
(out / "table_chart.json").write_text(json.dumps(chart, indent=1) + "\n")
EOF
"$BIN" plot bars --input "$OUT/table_chart.json" --out "$OUT/table.png" >&2
