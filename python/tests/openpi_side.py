"""Runs in .venv-openpi (openpi-client 0.1.2, numpy<2): the reference side of the compat tests.

    python openpi_side.py dump DIR          # write openpi-packed samples to DIR/<name>.bin
    python openpi_side.py check DIR         # decode DIR/<name>.bin (ours) with openpi, compare
    python openpi_side.py client HOST PORT N  # WebsocketClientPolicy against a server
Prints one JSON object on stdout.
"""

import json
import os
import sys

import numpy as np
from openpi_client import msgpack_numpy

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from wire_samples import same, samples  # noqa: E402


def dump(d):
    names = []
    for name, obj in samples().items():
        with open(os.path.join(d, name + ".bin"), "wb") as f:
            f.write(msgpack_numpy.packb(obj))
        names.append(name)
    return {"ok": True, "numpy": np.__version__, "written": names}


def check(d):
    errors, checked = [], []
    for name, obj in samples().items():
        with open(os.path.join(d, name + ".bin"), "rb") as f:
            data = f.read()
        try:
            same(obj, msgpack_numpy.unpackb(data), name)
            if data != msgpack_numpy.packb(obj):
                errors.append(f"{name}: bytes differ from openpi packb")
        except AssertionError as e:
            errors.append(str(e))
        checked.append(name)
    return {"ok": not errors, "errors": errors, "checked": checked, "numpy": np.__version__}


def client(host, port, n):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    pol = WebsocketClientPolicy(host=host, port=int(port))
    md = pol.get_server_metadata()
    rng = np.random.default_rng(0)
    replies = []
    for _ in range(int(n)):
        obs = {"point_cloud": rng.standard_normal((512, 3)).astype(np.float32),
               "agent_pos": rng.standard_normal(9).astype(np.float32)}
        r = pol.infer(obs)
        replies.append({"actions_shape": list(r["actions"].shape),
                        "actions_dtype": r["actions"].dtype.str,
                        "server_timing": sorted(r.get("server_timing", {}))})
    pol.reset()
    # a malformed request must come back as a text frame -> RuntimeError in the real client
    error = None
    try:
        pol.infer({"point_cloud": np.zeros((3, 3), np.float32)})
    except RuntimeError as e:
        error = str(e)
    return {"ok": True, "metadata": md, "replies": replies, "error": error}


def prompted(host, port):
    """A language policy: the same observation with two prompts, each on a fresh connection (so
    that both draw the same noise), then one without a prompt."""
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    rng = np.random.default_rng(0)
    obs = {"point_cloud": rng.uniform(0.0, 0.5, (512, 3)).astype(np.float32),
           "agent_pos": rng.uniform(0.0, 1.0, 9).astype(np.float32)}
    actions, md = {}, None
    for prompt in ("push the block left", "pick up the hammer"):
        pol = WebsocketClientPolicy(host=host, port=int(port))
        md = pol.get_server_metadata()
        actions[prompt] = pol.infer({**obs, "prompt": prompt})["actions"].tolist()
    error = None
    try:
        WebsocketClientPolicy(host=host, port=int(port)).infer(obs)
    except RuntimeError as e:
        error = str(e)
    return {"metadata": md, "actions": actions, "error": error}


if __name__ == "__main__":
    cmd = sys.argv[1]
    out = {"dump": dump, "check": check, "client": client, "prompted": prompted}[cmd](*sys.argv[2:])
    print(json.dumps(out))
