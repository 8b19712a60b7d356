"""Sends three oversized requests to a policy server and prints what it answers (issue 10's
request-memory check; read the server's peak RSS, e.g. `VmHWM` in /proc/PID/status, after it):

    python -m maniflow_envs.bigrequests --port 8000 [--mib 30]

1. a msgpack list of MIB M one-byte integers as `point_cloud` (a plain list, not a numpy array);
2. a MIB MiB uint8 numpy array of the wrong shape;
3. a valid MIB MiB uint8 cloud `[MIB M / 3, 3]`.
The server must be started with `--max-message-mib` above MIB.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from websockets.sync.client import connect

from . import wire


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m maniflow_envs.bigrequests")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--mib", type=int, default=30)
    p.add_argument("--agent-dim", type=int, default=2)
    a = p.parse_args(argv)
    n = a.mib << 20
    state = np.zeros(a.agent_dim, np.float32)
    cases = {
        f"list of {a.mib} M one-byte ints": wire.msgpack.packb(
            {"point_cloud": [1] * n, "agent_pos": state.tolist()}),
        f"{a.mib} MiB uint8 array, wrong shape": wire.pack(
            {"point_cloud": np.zeros((n,), np.uint8), "agent_pos": state}),
        f"{a.mib} MiB uint8 cloud [{n // 3}, 3]": wire.pack(
            {"point_cloud": np.zeros((n // 3, 3), np.uint8), "agent_pos": state}),
    }
    for name, msg in cases.items():
        with connect(f"ws://{a.host}:{a.port}/", max_size=None) as ws:
            ws.recv()  # metadata
            t = time.perf_counter()
            ws.send(msg)
            reply = ws.recv()
            what = reply[:120] if isinstance(reply, str) else "actions"
            print(f"{name} ({len(msg) >> 20} MiB): {what} in {time.perf_counter() - t:.2f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
