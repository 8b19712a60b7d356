#!/usr/bin/env bash
# Every registered objective on the same trunk, data and budget (issue 9): `configs/sim.toml`
# (point clouds, DiT-X) trained with `--set objective.kind=K` on the same expert episodes of a
# built-in task, evaluated at 1 and 10 steps on the same episode seeds. Prints a Markdown table
# (success with Wilson 95% interval, batch-1 latency).
#
# Usage: scripts/objectives_table.sh [OUT_DIR]
# Env:   TASK=avoid DEMOS=150 EPOCHS=40 EPISODES=50 KINDS="maniflow flow shortcut ddim regression"
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUT="${1:-$ROOT/runs/objectives}"
TASK="${TASK:-avoid}"
DEMOS="${DEMOS:-150}"
EPOCHS="${EPOCHS:-40}"
EPISODES="${EPISODES:-50}"
KINDS="${KINDS:-maniflow flow shortcut ddim regression}"
BIN="${MANIFLOW_BIN:-$ROOT/target/release/maniflow}"
[[ -x "$BIN" ]] || (cd "$ROOT" && cargo build --release -p maniflow-cli)
mkdir -p "$OUT"
data="$OUT/${TASK}_demos.zarr"
[[ -d "$data" ]] || "$BIN" sim demos --task "$TASK" --episodes "$DEMOS" --seed 0 --out "$data"
for kind in $KINDS; do
  run="$OUT/${TASK}_$kind"
  # A shortcut model samples with powers of two of steps: 8 instead of 10.
  many=10; [[ "$kind" == shortcut ]] && many=8
  [[ -f "$run/checkpoints/LATEST" ]] || "$BIN" train --config sim --data "$data" --out "$run" \
    --set "objective.kind=\"$kind\"" --set "train.epochs=$EPOCHS" --set "policy.num_inference_steps=$many"
  for steps in 1 $many; do
    report="$OUT/eval_${kind}_${steps}.json"
    [[ -f "$report" ]] || "$BIN" eval --checkpoint "$run" --env "sim:$TASK" --episodes "$EPISODES" \
      --seed 100000 --steps "$steps" --out "$report"
  done
done
python3 - "$OUT" "$TASK" $KINDS <<'PY'
import json, sys
from pathlib import Path
out, task, kinds = Path(sys.argv[1]), sys.argv[2], sys.argv[3:]
print(f"| objective | steps | {task} success | 95% CI | latency p50 | training |")
print("|---|---|---|---|---|---|")
for k in kinds:
    # Seconds of training, from the run's own metrics (the last line's elapsed time).
    lines = (out / f"{task}_{k}" / "metrics.jsonl").read_text().split("\n")
    train_s = json.loads([l for l in lines if l.strip()][-1])["time"]
    for s in [1, 8 if k == "shortcut" else 10]:
        r = json.loads((out / f"eval_{k}_{s}.json").read_text())
        lo, hi = r["success_ci95"]
        print(f"| {k} | {s} | {100 * r['success_rate']:.0f}% | {100 * lo:.0f}-{100 * hi:.0f}% | "
              f"{r['latency_ms']['median']:.2f} ms | {train_s:.0f} s |")
PY
