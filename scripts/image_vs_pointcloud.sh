#!/usr/bin/env bash
# Image ManiFlow vs point-cloud ManiFlow on the built-in simulator tasks (issue 7): the same
# expert episodes (seeds 0..) recorded once as 256-point clouds and once as 84 x 84 RGB images,
# the same training budget (epochs, batch, learning rate, warm-up) for `configs/sim.toml` and
# `configs/sim_image.toml`, evaluated at 1 and 10 Euler steps on the same episode seeds.
# Writes one JSON report per row and prints a Markdown table (success with Wilson 95% interval,
# batch-1 latency).
#
# Usage: scripts/image_vs_pointcloud.sh [OUT_DIR]
# Env:   DEMOS=100 EPOCHS=12 BATCH=32 EPISODES=50 TASKS="push avoid" MANIFLOW_BIN=...
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUT="${1:-$ROOT/runs/image_vs_pointcloud}"
DEMOS="${DEMOS:-100}"
EPOCHS="${EPOCHS:-12}"
BATCH="${BATCH:-32}"
EPISODES="${EPISODES:-50}"
TASKS="${TASKS:-push avoid}"
BIN="${MANIFLOW_BIN:-$ROOT/target/release/maniflow}"
[[ -x "$BIN" ]] || (cd "$ROOT" && cargo build --release -p maniflow-cli)
mkdir -p "$OUT"
budget=(--set "train.epochs=$EPOCHS" --set "train.batch_size=$BATCH" --set "train.lr=5.0e-4"
        --set "train.warmup_steps=100" --set "train.checkpoint_every=$EPOCHS" --set "train.val_every=$EPOCHS")
for task in $TASKS; do
  for modality in point_cloud image; do
    data="$OUT/${task}_${modality}.zarr"
    [[ -d "$data" ]] || "$BIN" sim demos --task "$task" --episodes "$DEMOS" --seed 0 --modality "$modality" --out "$data"
    config=sim; [[ "$modality" == image ]] && config=sim_image
    run="$OUT/${task}_${modality}"
    if [[ ! -f "$run/checkpoints/LATEST" ]]; then
      "$BIN" train --config "$config" --data "$data" --out "$run" "${budget[@]}"
    fi
    for steps in 1 10; do
      report="$OUT/eval_${task}_${modality}_${steps}.json"
      [[ -f "$report" ]] || "$BIN" eval --checkpoint "$run" --env "sim:$task" --episodes "$EPISODES" \
        --seed 100000 --steps "$steps" --out "$report"
    done
  done
done
python3 - "$OUT" $TASKS <<'PY'
import json, sys
from pathlib import Path
out, tasks = Path(sys.argv[1]), sys.argv[2:]
print("| task | observation | steps | success | 95% CI | latency p50 | training |")
print("|---|---|---|---|---|---|---|")
for t in tasks:
    for m in ["point_cloud", "image"]:
        # Seconds of training, from the run's own metrics (the last line's elapsed time).
        lines = (out / f"{t}_{m}" / "metrics.jsonl").read_text().split("\n")
        train_s = json.loads([l for l in lines if l.strip()][-1])["time"]
        for s in [1, 10]:
            r = json.loads((out / f"eval_{t}_{m}_{s}.json").read_text())
            lo, hi = r["success_ci95"]
            print(f"| {t} | {m} | {s} | {100 * r['success_rate']:.0f}% | {100 * lo:.0f}-{100 * hi:.0f}% | "
                  f"{r['latency_ms']['median']:.1f} ms | {train_s:.0f} s |")
PY
