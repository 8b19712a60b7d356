"""Evaluation loop against the test-only fake server."""

import json
import subprocess
import sys

import numpy as np
import pytest

from maniflow_envs.eval import wilson_interval

REPORT_KEYS = ["env", "episodes", "successes", "success_rate", "success_ci95",
               "mean_episode_length", "mean_time_to_success", "execution", "smoothness",
               "latency_ms", "policy_calls", "seed", "per_episode", "server_metadata"]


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


def test_async_execution_keeps_the_world_moving_while_the_policy_computes(tmp_path, fake_server_factory):
    """Issue 28: with --execution async --delay 3 (chunks of 16 from the observation on, 8
    executed), the client asks for whole chunks, runs the old chunk for 3 steps per call and
    waits only for the first; in sync execution it waits 3 steps for every call. A delay the
    chunks cannot cover is refused naming --delay."""
    out = tmp_path / "report.json"
    with fake_server_factory("--mode", "zeros", "--n-action-steps", "8", "--horizon", "16") as port:
        p = run_eval(port, out, "--episodes", 1, "--max-steps", 40, "--execution", "async",
                     "--delay", 3)
        assert p.returncode == 0, p.stderr
        r = json.loads(out.read_text())
        # Calls at steps 0, 8, 16, 24, 32: one per 8 steps, as in sync execution.
        assert r["policy_calls"] == 5 and r["per_episode"][0]["waited_steps"] == 3
        assert r["execution"] == {"mode": "async", "delay": 3}
        # The call of step 32 arrives at 35: 4 handovers, all between zero actions.
        assert r["smoothness"]["handovers"] == 4 and r["smoothness"]["max_jump"] == 0.0
        p = run_eval(port, out, "--episodes", 1, "--max-steps", 40, "--delay", 3)
        assert p.returncode == 0, p.stderr
        r = json.loads(out.read_text())
        assert r["policy_calls"] == 5 and r["per_episode"][0]["waited_steps"] == 15
        p = run_eval(port, out, "--episodes", 1, "--execution", "async", "--delay", 9)
        assert p.returncode == 2 and "--delay 9" in p.stderr and "at least 18" in p.stderr, p.stderr


def test_realtime_modes_send_the_rest_of_the_chunk_as_the_committed_prefix(tmp_path, fake_server_factory):
    """Issue 28: in rtc-trained / rtc-guided execution every call after an episode's first sends
    the rest of the current chunk (16 - 8 actions), the delay and the mode (the fake server
    refuses anything else); a server that lists no such mode is refused naming
    realtime_modes."""
    out = tmp_path / "report.json"
    with fake_server_factory("--mode", "zeros", "--n-action-steps", "8", "--horizon", "16",
                             "--realtime") as port:
        for mode in ("rtc-trained", "rtc-guided"):
            p = run_eval(port, out, "--episodes", 2, "--max-steps", 40, "--execution", mode,
                         "--delay", 3)
            assert p.returncode == 0, p.stderr
            r = json.loads(out.read_text())
            assert r["policy_calls"] == 10 and r["execution"] == {"mode": mode, "delay": 3}
    with fake_server_factory("--mode", "zeros", "--n-action-steps", "8", "--horizon", "16") as port:
        p = run_eval(port, out, "--episodes", 1, "--max-steps", 40, "--execution", "rtc-trained",
                     "--delay", 3)
        assert p.returncode != 0 and "realtime_modes" in p.stderr, p.stderr


def test_eval_sends_the_task_as_prompt_to_a_language_server(tmp_path, fake_server_factory):
    """A server that requires a prompt gets the task name (the authors' MetaWorld instruction)
    or the --prompt given; a wrong one fails the evaluation."""
    out = tmp_path / "report.json"
    with fake_server_factory("--mode", "zeros", "--require-prompt", "reach") as port:
        p = run_eval(port, out, "--episodes", 1, "--max-steps", 10)
        assert p.returncode == 0, p.stderr
        p = run_eval(port, out, "--episodes", 1, "--max-steps", 10, "--prompt", "push")
        assert p.returncode != 0 and "prompt" in p.stderr, p.stderr


def test_eval_metadata_mismatch(tmp_path, fake_server_factory):
    out = tmp_path / "report.json"
    with fake_server_factory("--mode", "zeros", "--channels", "6") as port:
        p = run_eval(port, out, "--episodes", 1, "--max-steps", 10)
    assert p.returncode != 0
    assert "server expects point_cloud [512, 6], the environment produces [512, 3]" in p.stderr
    assert not out.exists()


def test_history_holds_every_control_step():
    """The request carries the last n frames of *every* env step (the first one repeated at a
    reset), oldest first: the consecutive frames the training windows pair."""
    from maniflow_envs.eval import ObservationHistory, history_length

    def frame(i):
        return {"point_cloud": np.full((4, 3), i, np.float32), "agent_pos": np.full(9, i, np.float32)}

    h = ObservationHistory(2)
    h.reset(frame(0))
    r = h.request()
    assert r["point_cloud"].shape == (2, 4, 3) and r["agent_pos"].shape == (2, 9)
    assert r["agent_pos"][:, 0].tolist() == [0, 0]
    for i in (1, 2, 3):  # three actions of one chunk, played open-loop
        h.push(frame(i))
    assert h.request()["agent_pos"][:, 0].tolist() == [2, 3]
    one = ObservationHistory(1)
    one.reset(frame(5))
    assert one.request()["point_cloud"].shape == (4, 3)
    assert history_length({"n_obs_steps": 2, "accepts_history": True}) == 2
    assert history_length({"n_obs_steps": 2}) == 1


def test_image_requests_and_metadata():
    """Image policies: the history sends `image` frames; the metadata check names the feature
    the server expects when the client sends the other kind."""
    from maniflow_envs.eval import MetadataMismatch, ObservationHistory, check_metadata

    def frame(i):
        return {"image": np.full((8, 8, 3), i, np.uint8), "agent_pos": np.full(9, i, np.float32)}

    h = ObservationHistory(2, ("image", "agent_pos"))
    h.reset(frame(0))
    h.push(frame(1))
    r = h.request()
    assert set(r) == {"image", "agent_pos"} and r["image"].shape == (2, 8, 8, 3)
    assert r["image"].dtype == np.uint8 and r["image"][:, 0, 0, 0].tolist() == [0, 1]
    md = {"observation": {"image": [84, 84, 3], "agent_pos": [9]}, "action_dim": 4}
    check_metadata(md, 512, 3, image_size=84)
    with pytest.raises(MetadataMismatch, match="server expects image"):
        check_metadata(md, 512, 3, image_size=64)
    with pytest.raises(MetadataMismatch, match="`image`"):
        check_metadata(md, 512, 3)
