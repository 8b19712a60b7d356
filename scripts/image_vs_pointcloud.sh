#!/usr/bin/env bash
# Image ManiFlow vs point-cloud ManiFlow (issue 7): the same expert episodes (seeds 0..) recorded
# once as point clouds and once as 84 x 84 RGB images, the same training budget (epochs, batch,
# learning rate, warm-up) for the point-cloud and the image config, evaluated at 1 and 10 Euler
# steps on the same episode seeds. Writes one JSON report per row and prints a Markdown table
# (success with Wilson 95% interval, batch-1 latency, training time).
#
# ENV=sim (default): the built-in tasks, `configs/sim.toml` against `configs/sim_image.toml`.
# ENV=metaworld: MetaWorld through the project's client (scripts/setup_python.sh installs it),
# `configs/metaworld_cpu.toml` against `configs/metaworld_image_cpu.toml`, evaluated on seeds
# 1000.. (disjoint from the demonstrations' seeds 0..).
#
# Usage: scripts/image_vs_pointcloud.sh [OUT_DIR]
# Env:   ENV=sim|metaworld DEMOS EPOCHS BATCH EPISODES TASKS MANIFLOW_BIN
#        (sim defaults: DEMOS=100 EPOCHS=12 BATCH=32 EPISODES=50 TASKS="push avoid";
#         metaworld defaults: DEMOS=10 EPOCHS=8 BATCH=64 EPISODES=20
#         TASKS="button-press drawer-open door-open")
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
ENV="${ENV:-sim}"
OBJECTIVE=()
case "$ENV" in
  sim)
    OUT="${1:-$ROOT/runs/image_vs_pointcloud}"
    DEMOS="${DEMOS:-100}" EPOCHS="${EPOCHS:-12}" BATCH="${BATCH:-32}" EPISODES="${EPISODES:-50}"
    TASKS="${TASKS:-push avoid}" EVAL_SEED=100000
    CLOUD_CONFIG=sim IMAGE_CONFIG=sim_image ;;
  metaworld)
    OUT="${1:-$ROOT/runs/image_vs_pointcloud_metaworld}"
    DEMOS="${DEMOS:-10}" EPOCHS="${EPOCHS:-8}" BATCH="${BATCH:-64}" EPISODES="${EPISODES:-20}"
    TASKS="${TASKS:-button-press drawer-open door-open}" EVAL_SEED=1000
    CLOUD_CONFIG=metaworld_cpu IMAGE_CONFIG=metaworld_image_cpu
    # Both arms with ManiFlow's objective, as measured (`metaworld_cpu`'s own is the
    # clean-chunk flow target since issue 12; `metaworld_image_cpu`'s is ManiFlow's).
    OBJECTIVE=(--set 'objective.kind="maniflow"')
    [[ -n "${MANIFLOW_PYTHON:-}" ]] || export MANIFLOW_PYTHON="$ROOT/.venv-metaworld/bin/python"
    [[ -x "$MANIFLOW_PYTHON" ]] || "$ROOT/scripts/setup_python.sh" ;;
  *) echo "ENV must be sim or metaworld (got $ENV)" >&2; exit 2 ;;
esac
BIN="${MANIFLOW_BIN:-$ROOT/target/release/maniflow}"
[[ -x "$BIN" ]] || (cd "$ROOT" && cargo build --release -p maniflow-cli)
mkdir -p "$OUT"
budget=(--set "train.epochs=$EPOCHS" --set "train.batch_size=$BATCH" --set "train.lr=5.0e-4"
        --set "train.warmup_steps=100"
        --set "train.val_every=$EPOCHS")
for task in $TASKS; do
  for modality in point_cloud image; do
    data="$OUT/${task}_${modality}.zarr"
    [[ -d "$data" ]] || "$BIN" demos --env "$ENV:$task" --episodes "$DEMOS" --seed 0 \
      --modality "$modality" --out "$data"
    config=$CLOUD_CONFIG; [[ "$modality" == image ]] && config=$IMAGE_CONFIG
    run="$OUT/${task}_${modality}"
    if [[ ! -f "$run/checkpoints/LATEST" ]]; then
      "$BIN" train --config "$ROOT/configs/$config.toml" --data "$data" --out "$run" "${budget[@]}" \
        ${OBJECTIVE[@]+"${OBJECTIVE[@]}"}
    fi
    for steps in 1 10; do
      report="$OUT/eval_${task}_${modality}_${steps}.json"
      [[ -f "$report" ]] || "$BIN" eval --checkpoint "$run" --env "$ENV:$task" \
        --episodes "$EPISODES" --seed "$EVAL_SEED" --steps "$steps" --out "$report"
    done
  done
done
# The table (OUT/table.md, also printed) and its bar chart with the 95% intervals (OUT/table.png).
python3 - "$OUT" $TASKS <<'PY'
import json, sys
from pathlib import Path
out, tasks = Path(sys.argv[1]), sys.argv[2:]
md = ["| task | observation | steps | success | 95% CI | latency p50 | training |",
      "|---|---|---|---|---|---|---|"]
bars = []
for t in tasks:
    for m in ["point_cloud", "image"]:
        # Seconds of training, from the run's own metrics (the last line's elapsed time).
        lines = (out / f"{t}_{m}" / "metrics.jsonl").read_text().split("\n")
        train_s = json.loads([l for l in lines if l.strip()][-1])["time"]
        for s in [1, 10]:
            r = json.loads((out / f"eval_{t}_{m}_{s}.json").read_text())
            lo, hi = r["success_ci95"]
            md.append(f"| {t} | {m} | {s} | {100 * r['success_rate']:.0f}% | {100 * lo:.0f}-{100 * hi:.0f}% | "
                      f"{r['latency_ms']['median']:.1f} ms | {train_s:.0f} s |")
            bars.append(dict(group=t, series=f"{m.replace('_', ' ')}, {s} step{'s' if s > 1 else ''}",
                             value=r["success_rate"], lo=lo, hi=hi))
(out / "table.md").write_text("\n".join(md) + "\n")
print("\n".join(md))
chart = dict(title="point cloud against image policies, 95% interval", y_label="success", percent=True, bars=bars)
(out / "table_chart.json").write_text(json.dumps(chart, indent=1) + "\n")
PY
"$BIN" plot bars --input "$OUT/table_chart.json" --out "$OUT/table.png" >&2
