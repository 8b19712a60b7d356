"""The scripts' tables write a bar chart beside their Markdown: scripts/realtime_table.py on
eval reports it has never seen, then `maniflow plot bars` on the chart it wrote."""
import json
import struct
import subprocess
import sys
from pathlib import Path

from test_rust_server import maniflow_bin

ROOT = Path(__file__).resolve().parents[2]


def report(successes: int, episodes: int) -> dict:
    return {"env": "sim:push", "successes": successes, "episodes": episodes,
            "success_rate": successes / episodes,
            "smoothness": {"mean_jump": 0.05, "max_jump": 0.2, "mean_jerk": 0.01},
            "mean_time_to_success": 40.0}


def test_realtime_table_writes_markdown_and_a_chart_maniflow_draws(tmp_path):
    ev = tmp_path / "ev_push"
    ev.mkdir()
    # Two training seeds of one row (6/10 and 8/10), one seed of another (1/10).
    (ev / "push_s0_base_async_4_1.json").write_text(json.dumps(report(6, 10)))
    (ev / "push_s1_base_async_4_1.json").write_text(json.dumps(report(8, 10)))
    (ev / "push_s0_rtc_rtc-trained_4_1.json").write_text(json.dumps(report(1, 10)))
    (ev / "notes.json").write_text("{}")  # not a report: skipped with a message
    out = subprocess.run([sys.executable, str(ROOT / "scripts" / "realtime_table.py"), str(ev)],
                         capture_output=True, text=True, check=True)
    assert "skipping notes.json" in out.stderr
    md = (ev / "table.md").read_text()
    assert md.strip() == out.stdout.strip()
    assert "| sim:push | base | async | 4 | 1 | 2 | 70.0 ± 14.1 | 48-85 |" in md, md
    chart = json.loads((ev / "table_chart.json").read_text())
    assert chart["percent"] is True
    bars = {b["series"]: b for b in chart["bars"]}
    assert set(bars) == {"base async 1", "rtc rtc-trained 1"}
    assert abs(bars["base async 1"]["value"] - 0.7) < 1e-12
    # The pooled Wilson interval of 14/20 and of 1/10.
    assert abs(bars["base async 1"]["lo"] - 0.4810) < 1e-3 and abs(bars["base async 1"]["hi"] - 0.8546) < 1e-3
    assert abs(bars["rtc rtc-trained 1"]["lo"] - 0.0179) < 1e-3
    assert all(b["group"] == "push delay 4" for b in chart["bars"])
    png = tmp_path / "table.png"
    subprocess.run([maniflow_bin(), "plot", "bars", "--input", str(ev / "table_chart.json"),
                    "--out", str(png)], check=True, capture_output=True)
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = struct.unpack(">II", data[16:24])
    assert height == 350 and width > 300
    # A chart a script got wrong is refused with the field named, and no PNG is left half-written.
    chart["bars"][0]["hi"] = chart["bars"][0]["value"] - 0.1
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(chart))
    r = subprocess.run([maniflow_bin(), "plot", "bars", "--input", str(bad), "--out", str(tmp_path / "bad.png")],
                       capture_output=True, text=True)
    assert r.returncode != 0 and "bars[0].hi" in r.stderr, r.stderr
    assert not (tmp_path / "bad.png").exists()
