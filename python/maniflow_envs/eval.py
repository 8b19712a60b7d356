"""Evaluate a policy server (openpi protocol, e.g. the Rust ``maniflow`` server) on MetaWorld.

    python -m maniflow_envs.eval --task button-press --episodes 20 --seed 1000 \
        --host 127.0.0.1 --port 8000 --out REPORT.json [--max-steps 200] [--rgb] [--api-key K]

Per episode i (seed = --seed + i): open a NEW connection (the server keeps one observation
history per connection, so a new connection is a fresh history), reset the environment with the
episode seed, then loop

    send    {"point_cloud": float32 [To, 512, C], "agent_pos": float32 [To, 9]}
            (with --image-size N: {"image": uint8 [To, N, N, 3], "agent_pos": ...})
            (the last To = n_obs_steps control steps, oldest first, the first frame repeated
            at the start; one frame when the server does not accept histories)
    receive {"actions": [n, 4], ...}                                      (any float dtype)
    execute all n actions open-loop, stopping early on success or after --max-steps steps

With ``--execution async --delay D`` the world does not wait for the policy: each request asks
for the whole chunk (``full_chunk``), the old chunk keeps running for D control steps, and the
new one takes over at its action D (``execution.py``; the schedule of ``maniflow eval
--execution async`` on the built-in tasks). ``--execution sync --delay D`` counts the D steps
the world waits per call into the time to success.

Success = ``info["success"]`` at any step. Latency is measured on the client around each
``infer`` call (send + server work + receive), in ms.

The JSON report (same field names as the Rust ``maniflow eval``)::

    {"env": "metaworld:<task>", "episodes": N, "successes": k, "success_rate": k/N,
     "success_ci95": [lo, hi], "mean_episode_length": float,
     "latency_ms": {"median": .., "p95": .., "mean": ..}, "policy_calls": int, "seed": S,
     "per_episode": [{"seed": int, "success": bool, "length": int, "waited_steps": int}],
     "mean_time_to_success": float | null, "execution": {"mode": .., "delay": ..},
     "smoothness": {"handovers": .., "mean_jump": .., "max_jump": .., "mean_jerk": ..},
     "server_metadata": {...}}

``success_ci95`` is the Wilson score interval (z = 1.96); ``p95`` is numpy's linear-interpolated
95th percentile. The server metadata's observation shapes (``observation.point_cloud``,
``observation.agent_pos``, ``action_dim``) are checked against the environment when present.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np


def _log(msg: str) -> None:
    print(f"[eval] {msg}", file=sys.stderr, flush=True)


def wilson_interval(k: int, n: int, z: float = 1.96) -> list[float]:
    if n <= 0:
        return [0.0, 1.0]
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return [max(0.0, centre - half), min(1.0, centre + half)]


def json_safe(x: Any) -> Any:
    """Metadata may hold numpy values or bytes: make it JSON-serialisable."""
    if isinstance(x, dict):
        return {(k.decode("utf-8", "replace") if isinstance(k, bytes) else str(k)): json_safe(v)
                for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return json_safe(x.tolist())
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, bytes):
        return x.decode("utf-8", "replace")
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    return x


class MetadataMismatch(ValueError):
    pass


def server_wants_depth(md: dict) -> bool:
    """Whether the server's policy builds its ``point_cloud`` from depth images (metadata
    ``depth_cameras``): the client then sends the camera's depth frame under that key."""
    cams = md.get("depth_cameras")
    return isinstance(cams, dict) and "point_cloud" in cams


def _same_camera(theirs: dict, ours: dict) -> list[str]:
    """The fields of two ``depth_cameras`` tables that differ (numbers to 1e-6 relative)."""
    bad = []
    for key in ("width", "height", "fx", "fy", "cx", "cy", "depth_unit", "extrinsic"):
        a, b = np.asarray(theirs.get(key), dtype=object), np.asarray(ours.get(key), dtype=object)
        try:
            same = a.shape == b.shape and np.allclose(a.astype(float), b.astype(float),
                                                      rtol=1e-6, atol=1e-9)
        except (TypeError, ValueError):
            same = theirs.get(key) == ours.get(key)
        if not same:
            bad.append(f"{key} {theirs.get(key)!r} vs {ours.get(key)!r}")
    return bad


def check_metadata(md: dict, num_points: int, channels: int, agent_dim: int = 9,
                   action_dim: int = 4, image_size: int | None = None,
                   depth_camera: dict | None = None) -> None:
    """Fail clearly when the server expects other observation/action shapes (lenient if absent).
    With ``image_size`` the environment sends an ``image`` [n, n, 3] instead of a point cloud;
    when the server builds its cloud from depth (``depth_cameras``), the environment sends its
    camera's depth frame, and the server's camera must be ``depth_camera`` (the client's)."""
    problems = []
    obs = md.get("observation")
    depth = image_size is None and server_wants_depth(md)
    if depth:
        if depth_camera is None:
            problems.append("the server builds its point cloud from depth images; this "
                            "environment records none")
        else:
            diff = _same_camera(md["depth_cameras"]["point_cloud"], depth_camera)
            if diff:
                problems.append("the server's depth camera for point_cloud is not this "
                                "environment's: " + "; ".join(diff))
    if isinstance(obs, dict):
        visual = ({"image": [image_size, image_size, 3]} if image_size is not None
                  else {"point_cloud": [depth_camera["height"], depth_camera["width"]]}
                  if depth and depth_camera is not None
                  else {"point_cloud": [num_points, channels]})
        want = {**visual, "agent_pos": [agent_dim]}
        for key in ("image", "point_cloud"):
            if key in obs and key not in want:
                problems.append(f"server expects `{key}`, the environment sends "
                                f"{'an image' if image_size is not None else 'a point cloud'}")
        for key, shape in want.items():
            got = obs.get(key)
            if got is None:
                continue
            try:
                got_l = [int(v) for v in got]
            except (TypeError, ValueError):
                problems.append(f"observation.{key} = {got!r} is not a shape")
                continue
            # A negative entry is a wildcard (e.g. a server that accepts any number of points).
            if len(got_l) != len(shape) or any(g >= 0 and g != w for g, w in zip(got_l, shape)):
                problems.append(f"server expects {key} {got_l}, the environment produces {shape}")
    ad = md.get("action_dim")
    if ad is not None and ad != action_dim:
        problems.append(f"server action_dim = {ad}, MetaWorld needs {action_dim}")
    if problems:
        hint = (" (use --rgb for 6-channel point clouds, --num-points to change the count, "
                "--image-size for image policies)")
        raise MetadataMismatch("; ".join(problems) + hint)


def history_length(md: dict) -> int:
    """Frames per request: the server's ``n_obs_steps`` if it accepts whole histories, else 1."""
    if md.get("accepts_history") and isinstance(md.get("n_obs_steps"), int):
        return max(1, int(md["n_obs_steps"]))
    return 1


class ObservationHistory:
    """The last ``n`` observations of *every* control step (the first repeated at a reset), as
    the training windows see them; DP3's ``MultiStepWrapper`` does the same.

    The whole history goes into each request (``[n, points, C]``, ``[n, D]``): a client that plays
    a chunk of actions open-loop calls the server only every ``n_action_steps`` steps, so a
    history kept by the server from consecutive requests would pair frames that are
    ``n_action_steps`` steps apart instead of the consecutive frames of training.
    """

    def __init__(self, n: int, keys: tuple = ("point_cloud", "agent_pos"),
                 sources: dict | None = None) -> None:
        """``sources`` maps a request key to the observation key it is read from (``{"point_cloud":
        "depth"}`` for a server that builds its cloud from depth); default: the same key."""
        self.n = n
        self.keys = keys
        self.sources = sources or {}
        self.frames: list[dict] = []

    def reset(self, obs: dict) -> None:
        self.frames = [obs] * self.n

    def push(self, obs: dict) -> None:
        self.frames = (self.frames + [obs])[-self.n:]

    def request(self) -> dict:
        src = lambda k: self.sources.get(k, k)  # noqa: E731
        if self.n == 1:
            f = self.frames[-1]
            return {k: f[src(k)] for k in self.keys}
        return {k: np.stack([f[src(k)] for f in self.frames]) for k in self.keys}


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m maniflow_envs.eval",
                                description="Evaluate an openpi-protocol policy server on MetaWorld v3.")
    p.add_argument("--task", required=True)
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=1000, help="seed of episode 0 (episode i: seed+i)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--api-key", default=None)
    p.add_argument("--out", required=True, help="JSON report path")
    p.add_argument("--max-steps", type=int, default=200)
    p.add_argument("--rgb", action="store_true", help="send xyz+rgb (6-channel) point clouds")
    p.add_argument("--num-points", type=int, default=512)
    p.add_argument("--image-size", type=int, default=None,
                   help="send N x N RGB camera images (`image`, uint8) instead of point clouds, "
                        "for image policies")
    p.add_argument("--prompt", default=None,
                   help="instruction sent as the openpi `prompt` (default: the task name, the "
                        "authors' MetaWorld instruction; sent when the server requires one or "
                        "when given)")
    p.add_argument("--quiet", action="store_true", help="no per-episode log lines")
    p.add_argument("--record", default=None,
                   help="write a Rerun recording (.rrd) of each of the first --record-episodes "
                        "episodes into this folder (maniflow_envs.recording)")
    p.add_argument("--record-episodes", type=int, default=3)
    p.add_argument("--execution", choices=("sync", "async", "rtc-guided", "rtc-trained"),
                   default="sync",
                   help="sync: the world waits for each policy call; async: it keeps executing "
                        "the current chunk for --delay steps while the policy computes; "
                        "rtc-guided / rtc-trained: as async, sending the rest of the current "
                        "chunk for the new one to continue (the server's realtime_modes)")
    p.add_argument("--delay", type=int, default=0,
                   help="control steps one policy call takes (sync: steps the world waits)")
    p.add_argument("--one-frame", action="store_true",
                   help="send only the newest frame and let the server pair it with the frame of "
                        "the previous request (n_action_steps steps older when chunks are played "
                        "open-loop: NOT what the policy was trained on; for comparison only)")
    return p.parse_args(argv)


def evaluate(args: argparse.Namespace) -> dict:
    from .client import PolicyClient, ServerError
    from .execution import REALTIME_MODES, ChunkPlan, Smoothness, committed_request
    from .metaworld_pc import MetaWorldPointCloudEnv, normalize_task

    task = normalize_task(args.task)
    if args.episodes <= 0:
        raise ValueError(f"--episodes must be > 0 (got {args.episodes})")
    if args.max_steps <= 0:
        raise ValueError(f"--max-steps must be > 0 (got {args.max_steps})")
    image = getattr(args, "image_size", None)
    if image is not None and image <= 0:
        raise ValueError(f"--image-size must be > 0 (got {image})")
    # The depth frame comes with every cloud (cheap), for a server that builds clouds itself.
    env = MetaWorldPointCloudEnv(task, num_points=args.num_points, use_rgb=args.rgb,
                                 with_camera=image is None, rgb_image=image,
                                 depth=image is None)
    keys = ("image" if image is not None else "point_cloud", "agent_pos")
    if args.max_steps > env.max_path_length:
        env.close()
        raise ValueError(f"--max-steps must be <= {env.max_path_length}")
    latencies: list[float] = []
    per_episode = []
    server_metadata: dict = {}
    mode, delay = getattr(args, "execution", "sync"), getattr(args, "delay", 0)
    smooth = Smoothness()
    plan = None
    recorder = None
    if getattr(args, "record", None):
        from .recording import EpisodeRecorder
        recorder = EpisodeRecorder(args.record, args.record_episodes, f"metaworld:{task}")
        if recorder.error:
            _log(f"warning: {recorder.error}; the evaluation runs and its report is written")
    t_start = time.perf_counter()
    try:
        for i in range(args.episodes):
            seed = args.seed + i
            t_ep = time.perf_counter()
            with PolicyClient(args.host, args.port, api_key=args.api_key) as client:
                if i == 0:
                    server_metadata = client.metadata
                    check_metadata(server_metadata, args.num_points, env.channels,
                                   image_size=image,
                                   depth_camera=(env.camera.maniflow_camera()
                                                 if env.camera is not None else None))
                    # The actions of a chunk executed per cycle: `actions_per_reply` (the
                    # policy's n_action_steps cut at the end of its chunk) where the server says.
                    per_cycle = server_metadata.get("actions_per_reply",
                                                    server_metadata.get("n_action_steps", 1))
                    plan = ChunkPlan(mode, delay, server_metadata.get("chunk_length"), int(per_cycle))
                    if mode in REALTIME_MODES and mode not in server_metadata.get("realtime_modes", []):
                        raise ServerError(
                            f"--execution {mode}: the server's policy supports "
                            f"{server_metadata.get('realtime_modes', [])} (metadata realtime_modes)")
                obs = env.reset(seed)
                history = ObservationHistory(
                    1 if args.one_frame else history_length(server_metadata), keys,
                    {"point_cloud": "depth"} if image is None and server_wants_depth(server_metadata)
                    else None)
                history.reset(obs)
                length, success, calls, waited = 0, False, 0, 0
                prompt = args.prompt
                if prompt is None and server_metadata.get("requires_prompt"):
                    prompt = task
                if recorder:
                    recorder.episode_start(i, seed, prompt)
                    recorder.observation(0, obs)
                # The active chunk and the index of its next action; a chunk computed but not
                # arrived yet, with the step it arrives at.
                chunk, nxt, pending, executed = None, 0, None, []
                while length < args.max_steps and not success:
                    if pending is not None and pending[1] == length:
                        chunk, nxt, pending = pending[0], plan.first_index(False), None
                        smooth.handover(executed[-1], chunk[nxt])
                    first = chunk is None
                    horizon = plan.horizon if plan.is_async else (0 if first else len(chunk))
                    if first or (nxt >= horizon and pending is None):
                        request = history.request()
                        if prompt is not None:
                            request["prompt"] = prompt
                        if plan.is_async:
                            request["full_chunk"] = True
                        if mode in REALTIME_MODES and not first:
                            request.update(committed_request(chunk, nxt, delay, mode))
                        t0 = time.perf_counter()
                        result = client.infer(request)
                        latencies.append((time.perf_counter() - t0) * 1000.0)
                        calls += 1
                        waited += plan.waits(first)
                        if "actions" not in result:
                            raise ServerError(f"server reply lacks 'actions' (keys: {sorted(map(str, result))})")
                        actions = np.asarray(result["actions"], dtype=np.float64)
                        if actions.ndim != 2 or actions.shape[1] != 4 or actions.shape[0] < 1:
                            raise ServerError(f"server 'actions' has shape {list(actions.shape)}, expected [n>=1, 4]")
                        if not np.all(np.isfinite(actions)):
                            raise ServerError("server 'actions' contains NaN/inf")
                        if recorder:
                            recorder.policy_call(length, actions, latencies[-1])
                        start = plan.first_index(first)
                        if start == 0:
                            if executed:
                                smooth.handover(executed[-1], actions[0])
                            chunk, nxt = actions, 0
                        else:
                            # The world executes the old chunk while the policy computes.
                            pending = (actions, length + start)
                    a = chunk[nxt]
                    nxt += 1
                    last = length + 1 >= args.max_steps
                    obs, _r, _term, _trunc, info = env.step(a, render=not last)
                    executed.append(a)
                    if recorder:
                        recorder.action(length, a, bool(info["success"]))
                    length += 1
                    if not last:
                        history.push(obs)
                        if recorder:
                            recorder.observation(length, obs)
                    if info["success"]:
                        success = True
                smooth.episode(executed)
                if recorder:
                    recorder.episode_end(i, success, length, waited)
            per_episode.append({"seed": seed, "success": success, "length": length,
                                "waited_steps": waited})
            k = sum(e["success"] for e in per_episode)
            if not args.quiet:
                _log(f"episode {i + 1}/{args.episodes} seed={seed}: "
                     f"{'success' if success else 'failure'}, length {length}, {calls} calls, "
                     f"{time.perf_counter() - t_ep:.1f} s (running {k}/{i + 1})")
    finally:
        env.close()

    n = len(per_episode)
    k = sum(e["success"] for e in per_episode)
    lat = np.asarray(latencies, dtype=np.float64)
    to_success = [e["length"] + e["waited_steps"] for e in per_episode if e["success"]]
    report = {
        "env": f"metaworld:{task}",
        "episodes": n,
        "successes": k,
        "success_rate": k / n,
        "success_ci95": wilson_interval(k, n),
        "mean_episode_length": float(np.mean([e["length"] for e in per_episode])),
        "mean_time_to_success": float(np.mean(to_success)) if to_success else None,
        "execution": {"mode": mode, "delay": delay},
        "smoothness": smooth.report(),
        "latency_ms": {
            "median": float(np.median(lat)) if lat.size else 0.0,
            "p95": float(np.percentile(lat, 95)) if lat.size else 0.0,
            "mean": float(np.mean(lat)) if lat.size else 0.0,
        },
        "policy_calls": int(lat.size),
        "seed": args.seed,
        "per_episode": per_episode,
        "server_metadata": json_safe(server_metadata),
    }
    if recorder:
        report["recordings"] = [str(p) for p in recorder.recorded]
        if recorder.error:
            report["recording_error"] = recorder.error
    _log(f"total {time.perf_counter() - t_start:.1f} s")
    return report


def write_json(path: str, obj: dict) -> None:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", dir=out.parent)
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f, indent=2)
        f.write("\n")
    os.replace(tmp, out)


def summary_line(r: dict) -> str:
    lo, hi = r["success_ci95"]
    lat = r["latency_ms"]
    return (f"{r['env']}: {r['successes']}/{r['episodes']} success (rate {r['success_rate']:.3f}, "
            f"95% CI [{lo:.3f}, {hi:.3f}]), mean length {r['mean_episode_length']:.1f}, "
            f"{r['policy_calls']} calls, latency median {lat['median']:.1f} ms "
            f"p95 {lat['p95']:.1f} ms mean {lat['mean']:.1f} ms")


def main(argv=None) -> int:
    from .client import ServerError

    args = parse_args(argv)
    try:
        report = evaluate(args)
    except (ValueError, ServerError, ConnectionError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    write_json(args.out, report)
    print(summary_line(report))
    if report.get("recording_error"):
        # The report is written; the recording is what failed.
        print(f"error: {report['recording_error']} (the evaluation report was written to {args.out})",
              file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
