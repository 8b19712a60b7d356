#!/usr/bin/env bash
# Every registered objective on the same trunk, data and budget (issue 9): a config (default
# `configs/sim.toml`: point clouds, DiT-X) trained with `--set objective.kind=K` (and
# `train.seed=S` per seed) on the same expert episodes of a task, each evaluated at 1 and 10
# Euler steps (8 for shortcut, which samples with powers of two) on the same episode seeds.
# Writes OUT/compare.json (one row per objective, seed and step count: objective, seed, steps,
# success_rate, success_ci95, latency_ms, train_s), OUT/compare.md (the Markdown table and the
# mean +- std over seeds, also printed) and OUT/compare.png (a bar chart of success per
# objective and step count, mean over seeds).
#
# Usage: scripts/objectives_table.sh [OUT_DIR]
# Env:   ENV=sim TASK=avoid DEMOS=150 EPOCHS=40 EPISODES=50 SEEDS="0" KINDS="maniflow meanflow ..."
#        CONFIG (default: sim for ENV=sim, metaworld_cpu for ENV=metaworld)
#        EVAL_SEED (first evaluation episode seed; default 100000 for sim, 1000 for MetaWorld,
#        disjoint from the demonstrations' seeds 0..)
# MetaWorld, e.g.: ENV=metaworld TASK=button-press DEMOS=10 EPOCHS=30 EPISODES=20 \
#                  scripts/objectives_table.sh runs/objectives_button-press
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUT="${1:-$ROOT/runs/objectives}"
ENV="${ENV:-sim}"
TASK="${TASK:-avoid}"
DEMOS="${DEMOS:-150}"
EPOCHS="${EPOCHS:-40}"
EPISODES="${EPISODES:-50}"
SEEDS="${SEEDS:-0}"
KINDS="${KINDS:-maniflow meanflow flow consistency_fm shortcut ddim regression}"
BIN="${MANIFLOW_BIN:-$ROOT/target/release/maniflow}"
case "$ENV" in
  sim) CONFIG="${CONFIG:-sim}"; EVAL_SEED="${EVAL_SEED:-100000}" ;;
  metaworld) CONFIG="${CONFIG:-metaworld_cpu}"; EVAL_SEED="${EVAL_SEED:-1000}"
    [[ -x "$ROOT/.venv-metaworld/bin/python" ]] || "$ROOT/scripts/setup_python.sh" ;;
  *) echo "ENV must be sim or metaworld (got $ENV)" >&2; exit 2 ;;
esac
[[ -x "$BIN" ]] || (cd "$ROOT" && cargo build --release -p maniflow-cli)
mkdir -p "$OUT"
data="$OUT/${TASK}_demos.zarr"
if [[ ! -d "$data" ]]; then
  if [[ "$ENV" == sim ]]; then
    "$BIN" demos --env "sim:$TASK" --episodes "$DEMOS" --seed 0 --out "$data"
  else
    "$BIN" demos --env "metaworld:$TASK" --episodes "$DEMOS" --seed 0 --out "$data"
  fi
fi
for seed in $SEEDS; do
  for kind in $KINDS; do
    tag="$kind"; [[ "$seed" == 0 ]] || tag="${kind}_s$seed"
    run="$OUT/${TASK}_$tag"
    # A shortcut model samples with powers of two of steps: 8 instead of 10.
    many=10; [[ "$kind" == shortcut ]] && many=8
    # Train unless the run exists or both of its evaluation reports are already there.
    [[ -f "$run/checkpoints/LATEST" ]] || { [[ -f "$OUT/eval_${tag}_1.json" ]] \
      && [[ -f "$OUT/eval_${tag}_$many.json" ]]; } || "$BIN" train --config "$CONFIG" --data "$data" --out "$run" \
      --set "objective.kind=\"$kind\"" --set "train.epochs=$EPOCHS" \
      --set "policy.num_inference_steps=$many" --set "train.seed=$seed"
    for steps in 1 $many; do
      report="$OUT/eval_${tag}_${steps}.json"
      [[ -f "$report" ]] || "$BIN" eval --checkpoint "$run" --env "$ENV:$TASK" --episodes "$EPISODES" \
        --seed "$EVAL_SEED" --steps "$steps" --out "$report"
    done
  done
done
python3 - "$OUT" "$TASK" "$SEEDS" $KINDS <<'PY'
import json, sys
from pathlib import Path
out, task, seeds, kinds = Path(sys.argv[1]), sys.argv[2], sys.argv[3].split(), sys.argv[4:]
rows = []
for k in kinds:
    for seed in seeds:
        tag = k if seed == "0" else f"{k}_s{seed}"
        # Seconds of training, from the run's own metrics (the last line's elapsed time); None
        # when only the evaluation reports were kept.
        metrics = out / f"{task}_{tag}" / "metrics.jsonl"
        train_s = None
        if metrics.is_file():
            lines = [l for l in metrics.read_text().split("\n") if l.strip()]
            train_s = json.loads(lines[-1])["time"]
        for s in [1, 8 if k == "shortcut" else 10]:
            r = json.loads((out / f"eval_{tag}_{s}.json").read_text())
            rows.append(dict(objective=k, seed=int(seed), steps=s, task=task,
                             success_rate=r["success_rate"], success_ci95=r["success_ci95"],
                             latency_ms=r["latency_ms"], episodes=r["episodes"], train_s=train_s))
(out / "compare.json").write_text(json.dumps(rows, indent=1) + "\n")
md = [f"| objective | seed | steps | {task} success | 95% CI | latency p50 / p95 | training |",
      "|---|---|---|---|---|---|---|"]
for r in rows:
    lo, hi = r["success_ci95"]
    md.append(f"| {r['objective']} | {r['seed']} | {r['steps']} | {100 * r['success_rate']:.0f}% | "
              f"{100 * lo:.0f}-{100 * hi:.0f}% | {r['latency_ms']['median']:.2f} / "
              f"{r['latency_ms']['p95']:.2f} ms | "
              + ("n/a" if r["train_s"] is None else f"{r['train_s']:.0f} s") + " |")
# Mean and (sample) standard deviation over the seeds, per objective and step count.
groups = {}
for r in rows:
    groups.setdefault((r["objective"], r["steps"]), []).append(100 * r["success_rate"])
md += ["", f"| objective | steps | seeds | {task} success, mean +- std over seeds | per seed |",
       "|---|---|---|---|---|"]
for (k, s), v in groups.items():
    mean = sum(v) / len(v)
    std = (sum((x - mean) ** 2 for x in v) / (len(v) - 1)) ** 0.5 if len(v) > 1 else 0.0
    md.append(f"| {k} | {s} | {len(v)} | {mean:.1f} +- {std:.1f}% | "
              + " / ".join(f"{x:.0f}" for x in v) + " |")
(out / "compare.md").write_text("\n".join(md) + "\n")
print("\n".join(md))
PY
# The bar chart: mean success over training seeds per objective and step count, whiskers at
# mean +- std over seeds (the 95% Wilson interval when there is one seed).
python3 - "$OUT" <<'PY'
import json, math, sys
from pathlib import Path
out = Path(sys.argv[1])
rows = json.loads((out / "compare.json").read_text())
groups = {}
for r in rows:
    groups.setdefault((r["objective"], r["steps"]), []).append(r)
bars = []
for (k, s), rs in groups.items():
    v = [r["success_rate"] for r in rs]
    mean = sum(v) / len(v)
    if len(v) > 1:
        sd = math.sqrt(sum((x - mean) ** 2 for x in v) / (len(v) - 1))
        lo, hi = max(0.0, mean - sd), min(1.0, mean + sd)
    else:
        lo, hi = rs[0]["success_ci95"]
    bars.append(dict(group=k, series="1 step" if s == 1 else "many steps (8 or 10)", value=mean, lo=lo, hi=hi))
chart = dict(title=f"{rows[0]['task']}: success per objective", y_label="success", percent=True, bars=bars)
(out / "compare_chart.json").write_text(json.dumps(chart, indent=1) + "\n")
PY
"$BIN" plot bars --input "$OUT/compare_chart.json" --out "$OUT/compare.png" >&2
echo "wrote $OUT/compare.json, $OUT/compare.md, $OUT/compare.png" >&2
