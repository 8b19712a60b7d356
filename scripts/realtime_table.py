"""The real-time chunking table (issue 28) from the eval reports scripts/realtime_table.sh
writes: one row per task, policy, execution mode, delay and step count, with the mean and the
standard deviation over training seeds of the success rate, the mean and largest handover jump,
the jerk and the time to success, and the seeds' pooled 95% Wilson interval.

    python3 scripts/realtime_table.py EVDIR > table.md

It also writes EVDIR/table.md and EVDIR/table_chart.json, the success rates as a bar chart
for `maniflow plot bars --input EVDIR/table_chart.json --out EVDIR/table.png` (one group per
task and delay, one bar per policy, mode and step count, whiskers at the pooled 95% interval).

Report names: TASK_sSEED_POLICY_MODE_DELAY_STEPS.json (POLICY: base = trained without
committed prefixes, rtc = with train.realtime)."""
import json
import math
import re
import statistics
import sys
from collections import defaultdict
from pathlib import Path

NAME = re.compile(r"^(?P<task>[a-z][a-z-]*)_s(?P<seed>\d+)_(?P<policy>[a-z]+)_(?P<mode>[a-z-]+)_(?P<delay>\d+)_(?P<steps>\d+)\.json$")
MODES = ["sync", "async", "rtc-guided", "rtc-trained"]


def wilson(k: int, n: int, z: float = 1.96) -> tuple:
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def mean_std(xs: list) -> str:
    xs = [x for x in xs if x is not None]
    if not xs:
        return "n/a"
    m = statistics.mean(xs)
    s = statistics.stdev(xs) if len(xs) > 1 else 0.0
    return f"{m:.3f} ± {s:.3f}" if m < 1 else f"{m:.1f} ± {s:.1f}"


def main(argv: list) -> int:
    if len(argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    rows = defaultdict(list)
    for f in sorted(Path(argv[1]).glob("*.json")):
        m = NAME.match(f.name)
        if not m:
            print(f"skipping {f.name}: not TASK_sSEED_POLICY_MODE_DELAY_STEPS.json", file=sys.stderr)
            continue
        r = json.loads(f.read_text())
        key = (m["task"], m["policy"], m["mode"], int(m["delay"]), int(m["steps"]))
        rows[key].append(r)
    order = sorted(rows, key=lambda k: (k[0], k[3], MODES.index(k[2]) if k[2] in MODES else 9, k[1], k[4]))
    md = ["| task | policy | execution | delay | steps | seeds | success (mean ± std) | pooled 95% CI "
          "| mean jump | max jump | jerk | time to success |",
          "|---|---|---|---:|---:|---:|---|---|---|---|---|---|"]
    bars = []
    for key in order:
        task, policy, mode, delay, steps = key
        rs = rows[key]
        k = sum(r["successes"] for r in rs)
        n = sum(r["episodes"] for r in rs)
        lo, hi = wilson(k, n)
        rates = [100.0 * r["success_rate"] for r in rs]
        sm = [r.get("smoothness", {}) for r in rs]
        env = rs[0].get("env") or f"sim:{task}"
        label = env if env.endswith(":" + task) else f"{env} ({task} demos)"
        mean_rate = statistics.mean(rates) / 100.0
        bars.append(dict(group=f"{task} delay {delay}", series=f"{policy} {mode} {steps}",
                         value=mean_rate, lo=min(lo, mean_rate), hi=max(hi, mean_rate)))
        md.append(f"| {label} | {policy} | {mode} | {delay} | {steps} | {len(rs)} "
              f"| {statistics.mean(rates):.1f} ± {statistics.stdev(rates) if len(rates) > 1 else 0.0:.1f} "
              f"| {100 * lo:.0f}-{100 * hi:.0f} "
              f"| {mean_std([s.get('mean_jump') for s in sm])} "
              f"| {mean_std([s.get('max_jump') for s in sm])} "
              f"| {mean_std([s.get('mean_jerk') for s in sm])} "
              f"| {mean_std([r.get('mean_time_to_success') for r in rs])} |")
    out = Path(argv[1])
    (out / "table.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    chart = dict(title="real-time execution: success (mean over seeds), pooled 95% interval",
                 y_label="success", percent=True, bars=bars)
    (out / "table_chart.json").write_text(json.dumps(chart, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
