"""Load test of a policy server (openpi protocol): C concurrent clients, each sending R requests
of one observation step, measuring the per-request latency on the client.

    python -m maniflow_envs.loadtest --port 8000 --clients 4 --requests 200 \
        [--points 512] [--channels 3] [--agent-dim 9] [--processes P] [--out LOAD.json]

The clients are threads of P processes (default 1): with many clients in one Python process,
the interpreter lock delays each thread's handling of its reply, which then counts as server
latency; several processes, as several robots would be, measure the server more closely.

Prints and writes median / p99 / max latency (ms), requests per second and errors. When the
server reports where a request's time went (``server_timing`` with ``queue_ms`` and ``infer_ms``,
as ``maniflow serve`` does), also their median / p99 and those of the rest of the round trip
(``outside_ms``: the client's encoding and decoding, the socket, and the wait for the client's
own thread), which tells the server's share of the latency from the clients'.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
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
    p.add_argument("--processes", type=int, default=1)
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)

    procs = max(1, min(a.processes, a.clients))
    start = time.perf_counter()
    if procs == 1:
        samples, errors = run_clients(a, list(range(a.clients)))
    else:
        groups = [list(range(i, a.clients, procs)) for i in range(procs)]
        with multiprocessing.get_context("spawn").Pool(procs) as pool:
            results = pool.starmap(run_clients, [(a, g) for g in groups])
        samples = [x for lat, _ in results for x in lat]
        errors = [e for _, err in results for e in err]
    wall = time.perf_counter() - start
    lat = np.array([x[0] for x in samples]) if samples else np.zeros(1)
    report = {
        "clients": a.clients, "processes": procs, "requests": len(samples), "errors": errors,
        "wall_s": wall,
        "requests_per_s": len(samples) / wall if wall > 0 else 0.0,
        "latency_ms": {"median": float(np.median(lat)), "p99": float(np.percentile(lat, 99)),
                       "max": float(lat.max()), "mean": float(lat.mean())},
    }
    timed = np.array([x for x in samples if x[1] is not None]) if samples else np.zeros((0, 3))
    if len(timed):
        stats = lambda v: {"median": float(np.median(v)), "p99": float(np.percentile(v, 99))}  # noqa: E731
        server = timed[:, 1] + timed[:, 2]
        report["server_ms"] = {"queue": stats(timed[:, 1]), "infer": stats(timed[:, 2]),
                               "total": stats(server)}
        report["outside_ms"] = stats(timed[:, 0] - server)
    print(json.dumps(report, indent=1))
    if a.out:
        with open(a.out, "w") as f:
            json.dump(report, f, indent=1)
    return 0 if not errors else 1


def run_clients(a, ids: list[int]) -> tuple[list[tuple], list[str]]:
    """Clients `ids` as threads of this process; per request (round trip, the server's queue
    and inference time or None) in ms, and the errors."""
    latencies: list[tuple] = []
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
                    timing = r.get("server_timing") or {}
                    if "queue_ms" in timing and "infer_ms" in timing:
                        sample = (dt, float(timing["queue_ms"]), float(timing["infer_ms"]))
                    else:
                        sample = (dt, None, None)
                    with lock:
                        latencies.append(sample)
        except Exception as e:  # noqa: BLE001 - reported below
            with lock:
                errors.append(f"client {k}: {e}")

    threads = [threading.Thread(target=worker, args=(k,)) for k in ids]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return latencies, errors


if __name__ == "__main__":
    raise SystemExit(main())
