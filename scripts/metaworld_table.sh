#!/usr/bin/env bash
# Reproduces the MetaWorld single-task table of docs/notes/metaworld.md under the papers' protocol:
# for each task, 10 scripted-expert demonstrations (seeds 0..), a policy trained with
# configs/metaworld_cpu.toml (DiT-X, clean-chunk flow target) once per training seed, evaluated
# closed-loop every EVAL_EVERY epochs through the in-process policy server and the Python
# MetaWorld client (20 episodes, seeds 1000-1019, fixed and disjoint from the demo seeds) at 1
# and 10 Euler steps; the score is the mean of the top-5 evaluations, then mean +- std over
# training seeds.
# Needs scripts/setup_python.sh first (it is run here if the venv is missing).
#
# Usage: scripts/metaworld_table.sh [OUT_DIR] [TASK...]
# Env:   SEEDS=0,1,2 (training seeds; default 0)  EVAL_EVERY=40 (epochs: 4 evaluations over the
#        160 epochs, all of them in the top-5 mean; EVAL_EVERY=10 gives 16, of which the best 5
#        are a third, the proportion of DP3's released config, 15 evaluations over 3000 epochs;
#        about 4x the evaluation time)  MANIFLOW_BIN=...  CONFIG=metaworld_cpu (a preset or a file)
#        OVERRIDES='objective.kind="maniflow"' (extra `--set`s, here ManiFlow's objective;
#        space-separated key=value, each without spaces)
#        TABLE_ONLY=1 (print the table of the runs already in OUT_DIR, train nothing; for
#        tasks trained by several invocations side by side)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUT="${1:-$ROOT/runs/metaworld}"
shift || true
TASKS=("$@")
[[ ${#TASKS[@]} -gt 0 ]] || TASKS=(reach button-press drawer-open door-open push hammer basketball assembly)
SEEDS="${SEEDS:-0}"
EVAL_EVERY="${EVAL_EVERY:-40}"
CONFIG="${CONFIG:-metaworld_cpu}"
overrides=()
for kv in ${OVERRIDES:-}; do overrides+=(--set "$kv"); done
BIN="${MANIFLOW_BIN:-$ROOT/target/release/maniflow}"
cd "$ROOT"
if [[ "${TABLE_ONLY:-0}" != 1 ]]; then
[[ -x "$BIN" ]] || cargo build --release -p maniflow-cli
[[ -x "$ROOT/.venv-metaworld/bin/python" ]] || "$ROOT/scripts/setup_python.sh"
mkdir -p "$OUT"
for task in "${TASKS[@]}"; do
  dir="$OUT/$task"
  mkdir -p "$dir"
  start=$(date +%s)
  [[ -d "$dir/demos.zarr" ]] || "$BIN" demos --env "metaworld:$task" --episodes 10 --seed 0 --out "$dir/demos.zarr"
  t_demo=$(( $(date +%s) - start ))
  resume=(); [[ -d "$dir/run" ]] && resume=(--resume)
  "$BIN" train --config "$CONFIG" --data "$dir/demos.zarr" --out "$dir/run" --seeds "$SEEDS" "${resume[@]}" "${overrides[@]}" \
    --set "train.eval_env=\"metaworld:$task\"" --set "train.eval_every=$EVAL_EVERY" \
    --set "train.eval_steps=[1, 10]" --set train.eval_seed=1000 --set train.eval_episodes=20
  t_all=$(( $(date +%s) - start ))
  echo "{\"task\": \"$task\", \"demo_s\": $t_demo, \"train_and_eval_s\": $(( t_all - t_demo )), \"total_s\": $t_all}" > "$dir/timing.json"
  echo "== $task: demos ${t_demo}s, training + periodic evaluation $(( t_all - t_demo ))s"
done
fi
# One Markdown table from the runs' summary.json files (OUT/table.md, also printed), and its bar
# chart (OUT/table.png: top-5 mean +- std over training seeds, DP3's published mean +- std).
python3 - "$OUT" "${TASKS[@]}" <<'EOF'
import json, sys
from pathlib import Path
out, tasks = Path(sys.argv[1]), sys.argv[2:]
dp3 = {"reach": (24, 1), "button-press": (100, 0), "drawer-open": (100, 0), "door-open": (99, 1),
       "push": (51, 3), "hammer": (76, 4), "basketball": (98, 2), "assembly": (99, 1)}
md = ["| task | seeds | 1 step: top-5 mean | final | 10 steps: top-5 mean | final | DP3 | time per seed |",
      "|---|---|---|---|---|---|---|---|"]
bars = []
clamp = lambda v: min(1.0, max(0.0, v))
for t in tasks:
    s = json.loads((out / t / "run" / "summary.json").read_text())
    timing = json.loads((out / t / "timing.json").read_text())
    by = {r["inference_steps"]: r for r in s["summary"]}
    cell = lambda n, k: (f"{100 * by[n][k]['mean']:.0f} ± {100 * by[n][k]['std']:.0f}" if n in by else "n/a")
    ref = dp3.get(t)
    md.append(f"| {t} | {len(s['seeds'])} | {cell(1, 'top5_mean')} | {cell(1, 'final_rate')} | "
              f"{cell(10, 'top5_mean')} | {cell(10, 'final_rate')} | "
              f"{f'{ref[0]} ± {ref[1]}' if ref else 'n/a'} | {timing['train_and_eval_s'] / len(s['seeds']):.0f} s |")
    for n, label in [(1, "1 step"), (10, "10 steps")]:
        if n in by:
            m, sd = by[n]["top5_mean"]["mean"], by[n]["top5_mean"]["std"]
            bars.append(dict(group=t, series=label, value=m, lo=clamp(m - sd), hi=clamp(m + sd)))
    if ref:
        m, sd = ref[0] / 100, ref[1] / 100
        bars.append(dict(group=t, series="DP3 (paper)", value=m, lo=clamp(m - sd), hi=clamp(m + sd)))
(out / "table.md").write_text("\n".join(md) + "\n")
print("\n".join(md))
chart = dict(title="MetaWorld: top-5 mean success, mean +- std over training seeds", y_label="success",
             percent=True, bars=bars)
(out / "table_chart.json").write_text(json.dumps(chart, indent=1) + "\n")
EOF
[[ -x "$BIN" ]] || cargo build --release -p maniflow-cli
"$BIN" plot bars --input "$OUT/table_chart.json" --out "$OUT/table.png" >&2
