#!/usr/bin/env bash
# Clouds the simulator captured vs clouds maniflow builds from the same camera's depth images
# (issue 27): one set of expert episodes per task recorded with `--modality depth` (the sim's
# cloud and its depth image from the same rays, same noise), one policy trained on the stored
# clouds (`configs/sim.toml`) and one on the depth images (`configs/sim_depth.toml`: back-
# projection, crop and FPS at load, and again at every evaluation step from the depth image the
# sim sends), the same budget, evaluated on the same episode seeds at 1 and 2 Euler steps.
# Writes one JSON report per row, OUT/table.md (also printed) and OUT/table.png.
#
# Usage: scripts/depth_vs_cloud.sh [OUT_DIR]
# Env:   DEMOS=100 EPOCHS=12 BATCH=32 EPISODES=50 TASKS="push avoid" TRAIN_SEED=0 MANIFLOW_BIN
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUT="${1:-$ROOT/runs/depth_vs_cloud}"
DEMOS="${DEMOS:-100}" EPOCHS="${EPOCHS:-12}" BATCH="${BATCH:-32}" EPISODES="${EPISODES:-50}"
TASKS="${TASKS:-push avoid}" TRAIN_SEED="${TRAIN_SEED:-0}" EVAL_SEED=100000
BIN="${MANIFLOW_BIN:-$ROOT/target/release/maniflow}"
[[ -x "$BIN" ]] || (cd "$ROOT" && cargo build --release -p maniflow-cli)
mkdir -p "$OUT"
budget=(--set "train.epochs=$EPOCHS" --set "train.batch_size=$BATCH" --set "train.lr=5.0e-4"
        --set "train.warmup_steps=100" --set "train.val_every=$EPOCHS" --set "train.seed=$TRAIN_SEED")
for task in $TASKS; do
  data="$OUT/${task}_depth.zarr"
  [[ -d "$data" ]] || "$BIN" demos --env "sim:$task" --episodes "$DEMOS" --seed 0 \
    --modality depth --out "$data"
  for config in sim sim_depth; do
    run="$OUT/${task}_${config}"
    [[ -f "$run/checkpoints/LATEST" ]] || \
      "$BIN" train --config "$ROOT/configs/$config.toml" --data "$data" --out "$run" "${budget[@]}"
    for steps in 1 2; do
      report="$OUT/eval_${task}_${config}_${steps}.json"
      [[ -f "$report" ]] || "$BIN" eval --checkpoint "$run" --env "sim:$task" \
        --episodes "$EPISODES" --seed "$EVAL_SEED" --steps "$steps" --out "$report"
    done
  done
done
python3 - "$OUT" $TASKS <<'PY'
import json, sys
from pathlib import Path
out, tasks = Path(sys.argv[1]), sys.argv[2:]
names = {"sim": "stored clouds (sim)", "sim_depth": "clouds from depth (sim_depth)"}
md = ["| task | policy trained on | steps | success | 95% CI | latency p50 | training |",
      "|---|---|---|---|---|---|---|"]
bars = []
for t in tasks:
    for c in ["sim", "sim_depth"]:
        lines = (out / f"{t}_{c}" / "metrics.jsonl").read_text().split("\n")
        train_s = json.loads([l for l in lines if l.strip()][-1])["time"]
        for s in [1, 2]:
            r = json.loads((out / f"eval_{t}_{c}_{s}.json").read_text())
            lo, hi = r["success_ci95"]
            md.append(f"| {t} | {names[c]} | {s} | {100 * r['success_rate']:.0f}% | "
                      f"{100 * lo:.0f}-{100 * hi:.0f}% | {r['latency_ms']['median']:.1f} ms | {train_s:.0f} s |")
            bars.append(dict(group=t, series=f"{names[c]}, {s} step{'s' if s > 1 else ''}",
                             value=r["success_rate"], lo=lo, hi=hi))
(out / "table.md").write_text("\n".join(md) + "\n")
print("\n".join(md))
chart = dict(title="stored clouds against clouds built from depth, 95% interval", y_label="success",
             percent=True, bars=bars)
(out / "table_chart.json").write_text(json.dumps(chart, indent=1) + "\n")
PY
"$BIN" plot bars --input "$OUT/table_chart.json" --out "$OUT/table.png" >&2
