"""Compatibility with the REAL openpi-client 0.1.2 (runs it in .venv-openpi)."""

import json
import subprocess

from maniflow_envs import wire
from maniflow_envs.client import PolicyClient, ServerError
from conftest import TESTS
from wire_samples import same, samples

import numpy as np
import pytest


def run_openpi(py, *args, timeout=60):
    p = subprocess.run([py, str(TESTS / "openpi_side.py"), *map(str, args)],
                       capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_openpi_bytes_identical_and_decodable(openpi_python, tmp_path):
    res = run_openpi(openpi_python, "dump", tmp_path)
    assert res["numpy"].startswith("1."), res  # openpi side really runs numpy<2
    for name, obj in samples().items():
        theirs = (tmp_path / f"{name}.bin").read_bytes()
        assert wire.pack(obj) == theirs, f"{name}: our bytes differ from openpi's"
        same(obj, wire.unpack(theirs), name)


def test_openpi_decodes_ours(openpi_python, tmp_path):
    for name, obj in samples().items():
        (tmp_path / f"{name}.bin").write_bytes(wire.pack(obj))
    res = run_openpi(openpi_python, "check", tmp_path)
    assert res["ok"], res["errors"]
    assert len(res["checked"]) == len(samples())


def test_real_openpi_client_against_fake_server(openpi_python, fake_server_factory):
    with fake_server_factory("--mode", "zeros", "--n-action-steps", "8") as port:
        res = run_openpi(openpi_python, "client", "127.0.0.1", port, 3)
    md = res["metadata"]
    assert md["observation"] == {"point_cloud": [512, 3], "agent_pos": [9]}
    assert md["action_dim"] == 4 and md["n_action_steps"] == 8
    assert [r["actions_shape"] for r in res["replies"]] == [[8, 4]] * 3
    assert all(r["actions_dtype"] == "<f4" for r in res["replies"])
    assert res["replies"][0]["server_timing"] == ["infer_ms"]
    assert res["replies"][1]["server_timing"] == ["infer_ms", "prev_total_ms"]
    assert res["error"] and "Error in inference server" in res["error"] and "point_cloud has shape [3, 3]" in res["error"]


def test_our_client_against_fake_server(fake_server_factory):
    import urllib.request

    with fake_server_factory("--mode", "zeros", "--n-action-steps", "5", "--channels", "6") as port:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=10) as r:
            assert r.status == 200 and r.read() == b"OK\n"
        with PolicyClient("127.0.0.1", port) as c:
            assert c.metadata["observation"]["point_cloud"] == [512, 6]
            r = c.infer({"point_cloud": np.zeros((512, 6), np.float32),
                         "agent_pos": np.zeros(9, np.float32)})
            assert r["actions"].shape == (5, 4) and r["actions"].dtype == np.float32
            assert "infer_ms" in r["server_timing"]
            with pytest.raises(ServerError, match="point_cloud has shape"):
                c.infer({"point_cloud": np.zeros((512, 3), np.float32),
                         "agent_pos": np.zeros(9, np.float32)})


def test_client_connection_refused():
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    with pytest.raises(ConnectionError, match="cannot connect"):
        PolicyClient("127.0.0.1", port, open_timeout=2)
