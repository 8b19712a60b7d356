"""The Rust `maniflow serve` against the REAL openpi-client 0.1.2 (run from .venv-openpi).

Builds a checkpoint from the committed parity fixture (agent_pos 9, action 4, xyz clouds) with
`maniflow convert-reference`, serves it on a free port and drives it with openpi's
WebsocketClientPolicy. Needs the `maniflow` binary: $MANIFLOW_BIN, or target/{release,debug}.
"""

import json
import os
import re
import subprocess
import urllib.request
from pathlib import Path

import pytest

from test_openpi_compat import run_openpi

ROOT = Path(__file__).resolve().parents[2]


def maniflow_bin() -> str:
    if os.environ.get("MANIFLOW_BIN"):
        p = Path(os.environ["MANIFLOW_BIN"])
        return str(p if p.is_absolute() else ROOT / p)
    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    for profile in ("release", "debug"):
        p = target / profile / "maniflow"
        if p.is_file():
            return str(p)
    pytest.fail("no maniflow binary: build it (cargo build -p maniflow-cli) or set MANIFLOW_BIN")


def serve(ckpt, *extra):
    """`maniflow serve` on a free port for `ckpt` (with `extra` flags): yields the port."""
    proc = subprocess.Popen([maniflow_bin(), "serve", "--checkpoint", str(ckpt), "--port", "0", "--points", "512",
                             "--steps", "2", *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        m = re.search(r"ws://127\.0\.0\.1:(\d+)/", line)
        assert m, f"unexpected server banner: {line!r} {proc.stderr.read() if proc.poll() is not None else ''}"
        yield int(m.group(1))
    finally:
        proc.kill()
        proc.wait(timeout=10)


def parity_checkpoint(tmp_path):
    """The authors' point-cloud policy (parity fixture `xyz`) as a checkpoint."""
    fx = ROOT / "crates/maniflow/tests/fixtures/parity/xyz"
    ckpt = tmp_path / "ckpt"
    subprocess.run([maniflow_bin(), "convert-reference", "--state-dict", str(fx / "state_dict.safetensors"),
                    "--config", str(fx / "config.toml"), "--out", str(ckpt)], check=True, capture_output=True)
    return ckpt


@pytest.fixture
def rust_server(tmp_path):
    yield from serve(parity_checkpoint(tmp_path))


@pytest.fixture
def guided_server(tmp_path):
    """The parity fixture's policy served on Burn's ops, which also serves `rtc-guided`."""
    yield from serve(parity_checkpoint(tmp_path), "--inference", "burn", "--fps", "20")


@pytest.fixture
def language_server(tmp_path):
    """The authors' language-conditioned policy (parity fixture `lang`, tiny T5 encoder)."""
    fx = ROOT / "crates/maniflow/tests/fixtures/parity/lang"
    ckpt = tmp_path / "ckpt"
    subprocess.run([maniflow_bin(), "convert-reference", "--state-dict", str(fx / "state_dict.safetensors"),
                    "--config", str(fx / "config.toml"), "--out", str(ckpt), "--text-encoder",
                    str(ROOT / "crates/maniflow-text/tests/fixtures/t5_gated")], check=True, capture_output=True)
    yield from serve(ckpt)


def test_real_openpi_client_against_rust_server(openpi_python, rust_server):
    port = rust_server
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=10) as r:
        assert r.status == 200 and r.read() == b"OK\n"
    res = run_openpi(openpi_python, "client", "127.0.0.1", port, 3)
    md = res["metadata"]
    assert md["policy"] == "maniflow"
    assert md["observation"] == {"point_cloud": [512, 3], "agent_pos": [9]}
    assert md["action_dim"] == 4 and md["horizon"] == 4 and md["n_action_steps"] == 3
    assert [r["actions_shape"] for r in res["replies"]] == [[3, 4]] * 3
    assert all(r["actions_dtype"] == "<f4" for r in res["replies"])
    # openpi's `infer_ms`, the wait for a batch (`queue_ms`), and from the second reply on the
    # previous request's total.
    assert res["replies"][0]["server_timing"] == ["infer_ms", "queue_ms"]
    assert res["replies"][1]["server_timing"] == ["infer_ms", "prev_total_ms", "queue_ms"]
    # The malformed request (no agent_pos) came back as a text frame naming the key.
    assert res["error"] and "agent_pos" in res["error"], res["error"]
    # ...and the server is still up for the next client.
    again = run_openpi(openpi_python, "client", "127.0.0.1", port, 1)
    assert again["replies"][0]["actions_shape"] == [3, 4]


def test_real_openpi_client_prompt_reaches_a_language_policy(openpi_python, language_server):
    res = run_openpi(openpi_python, "prompted", "127.0.0.1", language_server)
    md = res["metadata"]
    assert md["requires_prompt"] is True
    assert md["observation"] == {"point_cloud": [512, 3], "agent_pos": [9]}
    left, hammer = res["actions"].values()
    assert len(left) == 3 and left != hammer, "the prompt must change the actions"
    assert res["error"] and "prompt" in res["error"], res["error"]


def test_committed_prefixes_are_served_and_bad_ones_named(guided_server):
    import numpy as np

    from maniflow_envs.client import PolicyClient, ServerError

    obs = {"point_cloud": np.random.default_rng(0).normal(size=(512, 3)).astype(np.float32),
           "agent_pos": np.zeros(9, np.float32), "full_chunk": True}
    with PolicyClient("127.0.0.1", guided_server) as client:
        md = client.metadata
        assert md["realtime_modes"] == ["rtc-guided"] and md["max_delay"] is None
        assert md["fps"] == 20.0 and md["chunk_length"] == 3
        assert {"prev_actions", "delay", "realtime"} <= set(md["request_options"])
        plain = np.asarray(client.infer({**obs, "seed": 3})["actions"])
        assert plain.shape == (3, 4)
        committed = np.full((2, 4), 0.5, np.float32)
        guided = np.asarray(client.infer({**obs, "seed": 3, "prev_actions": committed, "delay": 1,
                                          "realtime": "rtc-guided"})["actions"])
        # Pulled towards the committed actions where they overlap.
        assert np.linalg.norm(guided[:2] - committed) < np.linalg.norm(plain[:2] - committed)
        for extra, field in [
            ({"prev_actions": np.zeros((2, 3), np.float32), "delay": 1}, "prev_actions"),
            ({"prev_actions": np.full((2, 4), np.nan, np.float32), "delay": 1}, "prev_actions"),
            ({"prev_actions": committed, "delay": 3}, "delay"),
            ({"prev_actions": committed, "delay": 1, "realtime": "rtc-trained"}, "realtime"),
        ]:
            with pytest.raises(ServerError, match=field):
                client.infer({**obs, **extra})
        # The connection keeps serving.
        assert np.asarray(client.infer({**obs, "seed": 3})["actions"]).shape == (3, 4)

