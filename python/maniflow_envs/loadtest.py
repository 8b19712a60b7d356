"""Load test of a policy server (openpi protocol): C concurrent clients, each sending R requests
of one observation step, measuring the per-request latency on the client.

    python -m maniflow_envs.loadtest --port 8000 --clients 4 --requests 200 \
        [--points 512] [--channels 3] [--agent-dim 9] [--out LOAD.json]

Prints and writes median / p99 / max latency (ms), requests per second and errors.
"""

from __future__ import annotations

import argparse
import json
import threading
import time

import numpy as np

from maniflow_envs.client import PolicyClient


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m maniflow_envs.loadtest")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--clients", type=int, default=4)
    p.add_argument("--requests", type=int, default=200)
    p.add_argument("--points", type=int, default=512)
    p.add_argument("--channels", type=int, default=3)
    p.add_argument("--agent-dim", type=int, default=9)
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)

    latencies: list[float] = []
    errors: list[str] = []
    lock = threading.Lock()

    def worker(k: int) -> None:
        rng = np.random.default_rng(k)
        try:
            with PolicyClient(a.host, a.port) as c:
                for _ in range(a.requests):
                    obs = {"point_cloud": rng.standard_normal((a.points, a.channels)).astype(np.float32),
                           "agent_pos": rng.standard_normal(a.agent_dim).astype(np.float32)}
                    t0 = time.perf_counter()
                    r = c.infer(obs)
                    dt = (time.perf_counter() - t0) * 1e3
                    assert "actions" in r
                    with lock:
                        latencies.append(dt)
        except Exception as e:  # noqa: BLE001 - reported below
            with lock:
                errors.append(f"client {k}: {e}")

    start = time.perf_counter()
    threads = [threading.Thread(target=worker, args=(k,)) for k in range(a.clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - start
    lat = np.array(latencies) if latencies else np.zeros(1)
    report = {
        "clients": a.clients, "requests": len(latencies), "errors": errors, "wall_s": wall,
        "requests_per_s": len(latencies) / wall if wall > 0 else 0.0,
        "latency_ms": {"median": float(np.median(lat)), "p99": float(np.percentile(lat, 99)),
                       "max": float(lat.max()), "mean": float(lat.mean())},
    }
    print(json.dumps(report, indent=1))
    if a.out:
        with open(a.out, "w") as f:
            json.dump(report, f, indent=1)
    return 0 if not errors else 1


if __name__ == "__main__":
    raise SystemExit(main())
