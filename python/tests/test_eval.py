"""Evaluation loop against the test-only fake server."""

import json
import subprocess
import sys

import pytest

from maniflow_envs.eval import wilson_interval

REPORT_KEYS = ["env", "episodes", "successes", "success_rate", "success_ci95",
               "mean_episode_length", "latency_ms", "policy_calls", "seed", "per_episode",
               "server_metadata"]


def run_eval(port, out, *extra):
    return subprocess.run(
        [sys.executable, "-W", "ignore", "-m", "maniflow_envs.eval", "--task", "reach",
         "--host", "127.0.0.1", "--port", str(port), "--out", str(out), *map(str, extra)],
        capture_output=True, text=True, timeout=120)


def test_wilson():
    lo, hi = wilson_interval(17, 20)
    assert abs(lo - 0.6396) < 1e-3 and abs(hi - 0.9476) < 1e-3
    assert wilson_interval(0, 2)[0] == 0.0 and wilson_interval(2, 2)[1] == 1.0


def test_eval_expert_two_episodes(tmp_path, fake_server_factory):
    out = tmp_path / "report.json"
    with fake_server_factory("--mode", "expert", "--task", "reach", "--seed", "1000") as port:
        p = run_eval(port, out, "--episodes", 2, "--seed", 1000, "--max-steps", 60)
    assert p.returncode == 0, p.stderr
    assert "metaworld:reach: 2/2 success" in p.stdout
    r = json.loads(out.read_text())
    assert list(r) == REPORT_KEYS
    assert r["episodes"] == 2 and r["successes"] == 2 and r["success_rate"] == 1.0
    assert r["seed"] == 1000 and [e["seed"] for e in r["per_episode"]] == [1000, 1001]
    assert all(e["success"] and 0 < e["length"] < 60 for e in r["per_episode"])
    assert r["mean_episode_length"] == sum(e["length"] for e in r["per_episode"]) / 2
    assert set(r["latency_ms"]) == {"median", "p95", "mean"}
    # n_action_steps = 8: one call per started chunk
    assert r["policy_calls"] == sum(-(-e["length"] // 8) for e in r["per_episode"])
    assert r["server_metadata"]["policy"] == "fake-expert"
    assert r["success_ci95"] == pytest.approx(wilson_interval(2, 2))


def test_eval_zeros_fails_full_length(tmp_path, fake_server_factory):
    out = tmp_path / "report.json"
    with fake_server_factory("--mode", "zeros", "--n-action-steps", "16") as port:
        p = run_eval(port, out, "--episodes", 1, "--max-steps", 40)
    assert p.returncode == 0, p.stderr
    r = json.loads(out.read_text())
    assert r["successes"] == 0 and r["per_episode"][0]["length"] == 40 and r["policy_calls"] == 3


def test_eval_metadata_mismatch(tmp_path, fake_server_factory):
    out = tmp_path / "report.json"
    with fake_server_factory("--mode", "zeros", "--channels", "6") as port:
        p = run_eval(port, out, "--episodes", 1, "--max-steps", 10)
    assert p.returncode != 0
    assert "server expects point_cloud [512, 6], the environment produces [512, 3]" in p.stderr
    assert not out.exists()
