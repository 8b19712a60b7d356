"""The first-action probe against the test-only fake server."""

import json
import subprocess
import sys

import numpy as np
import pytest

from maniflow_envs.probe import draw_spread, parse_seeds, statistics


def test_statistics_on_hand_computed_numbers():
    expert = np.array([[0.0, 1.0], [1.0, 1.0], [2.0, 1.0]])
    policy = np.array([[0.0, 0.0], [0.5, 0.3], [1.0, 0.6]])
    s = statistics(expert, policy)
    assert s["correlation"][0] == pytest.approx(1.0)
    assert s["slope"][0] == pytest.approx(0.5)
    assert s["mean_abs_error"][0] == pytest.approx(0.5)
    # A constant expert channel has no correlation and no slope.
    assert s["correlation"][1] is None and s["slope"][1] is None
    assert s["mean_abs_error"][1] == pytest.approx((1.0 + 0.7 + 0.4) / 3)


def test_draw_spread_on_hand_computed_numbers():
    # 2 seeds x 2 draws x 1 channel: std over draws 1.0 and 0.0, mean 0.5.
    draws = np.array([[[1.0], [3.0]], [[5.0], [5.0]]])
    assert draw_spread(draws) == [pytest.approx(0.5)]


def test_parse_seeds():
    assert parse_seeds("1000-1003") == [1000, 1001, 1002, 1003]
    assert parse_seeds("0,3,7") == [0, 3, 7]
    for bad in ["5-1", "a-b", "1,x"]:
        with pytest.raises(ValueError, match="--seeds"):
            parse_seeds(bad)


def test_the_expert_follows_itself(tmp_path, fake_server_factory):
    """Against the scripted expert (one connection per seed, as the probe opens them) the first
    actions agree exactly: correlation and slope 1, no error, in every axis the goal moves."""
    out = tmp_path / "probe.json"
    with fake_server_factory("--mode", "expert", "--task", "reach", "--seed", "1000") as port:
        p = subprocess.run(
            [sys.executable, "-W", "ignore", "-m", "maniflow_envs.probe", "--task", "reach",
             "--port", str(port), "--seeds", "1000-1004", "--draws", "1", "--out", str(out)],
            capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "reach first action over 5 seeds" in p.stdout
    r = json.loads(out.read_text())
    assert r["seeds"] == [1000, 1001, 1002, 1003, 1004] and len(r["per_seed"]) == 5
    varying = [c for c in range(3) if r["expert_std"][c] > 1e-3]
    assert varying, r["expert_std"]
    for c in varying:
        assert r["correlation"][c] == pytest.approx(1.0, abs=1e-5)
        assert r["slope"][c] == pytest.approx(1.0, abs=1e-4)
    assert max(r["mean_abs_error"]) < 1e-5
    # One draw per seed: no spread over draws.
    assert r["draw_std"] == [0.0, 0.0, 0.0]
    assert all(len(row["draws"]) == 1 for row in r["per_seed"])


def test_no_server_is_a_clear_error():
    p = subprocess.run(
        [sys.executable, "-W", "ignore", "-m", "maniflow_envs.probe", "--task", "reach",
         "--port", "1", "--seeds", "1000-1000"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    assert "cannot connect to policy server" in p.stderr and "Traceback" not in p.stderr
