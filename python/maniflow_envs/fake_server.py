"""TEST HELPER ONLY (not a policy): a tiny openpi-protocol server for testing clients offline.

    python -m maniflow_envs.fake_server [--host 127.0.0.1] [--port 8000|0] \
        [--mode zeros|expert] [--task reach] [--seed 1000] [--n-action-steps 8] [--horizon 16] \
        [--num-points 512] [--channels 3]

It speaks the protocol of the openpi reference server: on connect it sends the metadata map
(binary msgpack frame); then every binary request map gets one reply map
``{"actions": float32 [n_action_steps, 4], "server_timing": {"infer_ms": .., "prev_total_ms": ..}}``
(``prev_total_ms`` from the second reply on). A malformed request (not a binary msgpack map, or
``point_cloud`` / ``agent_pos`` missing or of the wrong shape/dtype) is answered with a TEXT frame
carrying the error, then the connection is closed with code 1011. ``GET /healthz`` -> 200 ``OK\\n``.

A request with ``full_chunk: true`` gets the whole chunk from the observation on
(``chunk_length = horizon`` actions, metadata ``chunk_length``; ``zeros`` mode only).

Modes:
  * ``zeros``: all-zero actions.
  * ``expert``: the MetaWorld scripted expert, driven by a *shadow* copy of the environment (no
    rendering): the k-th connection (k = 0, 1, ...) resets its shadow env with seed ``--seed + k``
    and, per request, returns the next ``n_action_steps`` expert actions while stepping the
    shadow env with them. Because the simulation is deterministic, this tracks an evaluation
    client that opens one connection per episode with seeds ``--seed, --seed + 1, ...`` and
    executes every returned action (``maniflow_envs.eval``). A mismatch between the received
    ``agent_pos`` and the shadow state is logged to stderr.

The server prints ``fake_server listening on ws://HOST:PORT`` on stdout once ready (useful with
``--port 0``).
"""

from __future__ import annotations

import argparse
import asyncio
import http
import itertools
import sys
import time
import traceback

import numpy as np
from websockets.asyncio.server import serve
from websockets.exceptions import ConnectionClosed
from websockets.frames import CloseCode

from . import wire


def _log(msg: str) -> None:
    print(f"[fake_server] {msg}", file=sys.stderr, flush=True)


class FakePolicy:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.metadata = {
            "policy": f"fake-{args.mode}",
            "observation": {"point_cloud": [args.num_points, args.channels], "agent_pos": [9]},
            "action_dim": 4,
            "horizon": args.horizon,
            "n_action_steps": args.n_action_steps,
            "n_obs_steps": 1,
            "chunk_length": args.horizon,
        }
        if args.require_prompt is not None:
            self.metadata["requires_prompt"] = True
        if args.realtime:
            self.metadata["realtime_modes"] = ["rtc-trained", "rtc-guided"]
            self.metadata["max_delay"] = args.horizon // 2
        self._counter = itertools.count()

    def new_session(self) -> "Session":
        return Session(self, next(self._counter))


class Session:
    """Per-connection state (the real server keeps the observation history here)."""

    def __init__(self, policy: FakePolicy, index: int) -> None:
        self.args = policy.args
        self.index = index
        self.calls = 0
        self.env = None
        if self.args.mode == "expert":
            from .metaworld_pc import MetaWorldPointCloudEnv

            self.env = MetaWorldPointCloudEnv(self.args.task, with_camera=False)
            self.obs = self.env.reset(self.args.seed + index, render=False)

    def validate(self, obs) -> None:
        a = self.args
        if not isinstance(obs, dict):
            raise ValueError(f"observation must be a map, got {type(obs).__name__}")
        for key, shape in (("point_cloud", (a.num_points, a.channels)), ("agent_pos", (9,))):
            if key not in obs:
                raise ValueError(f"observation lacks {key!r} (keys: {sorted(map(str, obs))})")
            v = obs[key]
            if not isinstance(v, np.ndarray):
                raise ValueError(f"{key} must be an ndarray, got {type(v).__name__}")
            if v.dtype != np.float32:
                raise ValueError(f"{key} must be float32, got {v.dtype}")
            if v.shape != shape:
                raise ValueError(f"{key} has shape {list(v.shape)}, expected {list(shape)}")
        if a.require_prompt is not None and obs.get("prompt") != a.require_prompt:
            raise ValueError(f"prompt must be {a.require_prompt!r}, got {obs.get('prompt')!r}")

    def check_prefix(self, obs: dict) -> None:
        """With --realtime: every request of a connection after its first must carry the rest
        of the previous chunk (``horizon - n_action_steps`` actions at a cycle's end) and a
        delay no longer than it; the first must carry none."""
        a, first = self.args, self.calls == 0
        self.calls += 1
        if not a.realtime or not obs.get("full_chunk"):
            return
        prefix = obs.get("prev_actions")
        if first:
            if prefix is not None:
                raise ValueError("prev_actions on the first request of an episode")
            return
        if prefix is None:
            raise ValueError(f"request {self.calls} of this connection lacks prev_actions")
        want = (a.horizon - a.n_action_steps, 4)
        if not isinstance(prefix, np.ndarray) or prefix.shape != want:
            raise ValueError(f"prev_actions: expected shape {list(want)}, got "
                             f"{getattr(prefix, 'shape', type(prefix).__name__)}")
        if not 0 <= int(obs.get("delay", -1)) <= want[0]:
            raise ValueError(f"delay {obs.get('delay')!r} outside 0..={want[0]}")
        if obs.get("realtime") not in self.policy_modes():
            raise ValueError(f"realtime {obs.get('realtime')!r}")

    def policy_modes(self) -> list:
        return ["rtc-trained", "rtc-guided"] if self.args.realtime else []

    def infer(self, obs: dict) -> dict:
        self.validate(obs)
        self.check_prefix(obs)
        n = self.args.n_action_steps
        if obs.get("full_chunk"):
            if self.env is not None:
                raise ValueError("full_chunk: the expert mode replies executed actions only")
            n = self.args.horizon
        actions = np.zeros((n, 4), dtype=np.float32)
        if self.env is not None:
            got = obs["agent_pos"]
            want = self.obs["agent_pos"]
            if not np.allclose(got, want, atol=1e-4):
                _log(f"session {self.index}: agent_pos differs from the shadow env "
                     f"(max |d| = {float(np.max(np.abs(got - want))):.2e}): client out of sync?")
            for i in range(n):
                if self.env.steps >= self.env.max_path_length:
                    break
                actions[i] = self.env.expert_action(self.obs["full_state"])
                self.obs, *_ = self.env.step(actions[i], render=False)
        return {"actions": actions}

    def close(self) -> None:
        if self.env is not None:
            self.env.close()


def _health(connection, request):
    if request.path == "/healthz":
        return connection.respond(http.HTTPStatus.OK, "OK\n")
    return None


async def _handler(ws, policy: FakePolicy) -> None:
    session = policy.new_session()
    try:
        await ws.send(wire.pack(policy.metadata))
        prev_total = None
        while True:
            try:
                msg = await ws.recv()
            except ConnectionClosed:
                break
            t0 = time.monotonic()
            try:
                if isinstance(msg, str):
                    raise ValueError("expected a binary msgpack frame, got a text frame")
                obs = wire.unpack(msg)
                t1 = time.monotonic()
                result = session.infer(obs)
                result["server_timing"] = {"infer_ms": (time.monotonic() - t1) * 1000.0}
                if prev_total is not None:
                    result["server_timing"]["prev_total_ms"] = prev_total * 1000.0
                await ws.send(wire.pack(result))
                prev_total = time.monotonic() - t0
            except ConnectionClosed:
                break
            except Exception:
                tb = traceback.format_exc()
                _log(f"session {session.index}: bad request:\n{tb}")
                try:
                    await ws.send(tb)
                    await ws.close(code=CloseCode.INTERNAL_ERROR,
                                   reason="Internal server error. Traceback included in previous frame.")
                except ConnectionClosed:
                    pass
                break
    finally:
        session.close()


async def _serve(args: argparse.Namespace) -> None:
    policy = FakePolicy(args)
    async with serve(
        lambda ws: _handler(ws, policy),
        args.host,
        args.port,
        compression=None,
        max_size=None,
        process_request=_health,
    ) as server:
        port = server.sockets[0].getsockname()[1]
        print(f"fake_server listening on ws://{args.host}:{port}", flush=True)
        await server.serve_forever()


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m maniflow_envs.fake_server",
                                description="Test-only openpi-protocol server (zeros / scripted expert).")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000, help="0 = pick a free port")
    p.add_argument("--mode", choices=("zeros", "expert"), default="zeros")
    p.add_argument("--task", default="reach", help="MetaWorld task for --mode expert")
    p.add_argument("--seed", type=int, default=1000, help="shadow-env seed of the first connection")
    p.add_argument("--n-action-steps", type=int, default=8)
    p.add_argument("--horizon", type=int, default=16)
    p.add_argument("--realtime", action="store_true",
                   help="serve real-time chunking: check every request's committed prefix")
    p.add_argument("--num-points", type=int, default=512)
    p.add_argument("--channels", type=int, default=3)
    p.add_argument("--require-prompt", default=None,
                   help="act as a language-conditioned server: advertise requires_prompt and "
                        "refuse requests whose `prompt` is not this text")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        asyncio.run(_serve(args))
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
