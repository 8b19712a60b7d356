"""Scripted-expert demonstrations for one MetaWorld v3 task, written as a DP3 zarr replay buffer.

    python -m maniflow_envs.demos --task button-press --episodes 10 --seed 0 --out DATA.zarr \
        [--max-steps 200] [--rgb] [--max-attempts K] [--overwrite]

Episode convention (as DP3's ``gen_demonstration_expert.py`` + ``MetaWorldEnv``): every episode
runs for exactly ``--max-steps`` steps (DP3: 200) -- it does NOT stop when success is reached;
an episode is kept iff ``info["success"]`` was true at some step, failed ones are discarded and
the next seed is tried. Each stored frame t holds the observation *before* action t and action t
(the unclipped expert output), so an episode contributes ``max_steps`` frames.

Seeds: attempt i uses seed ``--seed + i`` (i = 0, 1, ...) until ``--episodes`` successes, giving
up after ``--max-attempts`` attempts (default 5 * episodes + 10).

Layout (zarr v2, Blosc(zstd, clevel 3, byte shuffle), chunks of 100 frames)::

    data/point_cloud (T, 512, 3|6) f32   data/state (T, 9) f32   data/full_state (T, 39) f32
    data/depth (T, 128, 128) f32 with --depth (metres; root attribute ``depth_camera``)
    data/action (T, 4) f32               meta/episode_ends (E,) i64 (cumulative end indices)

Root attributes record the task, seeds and settings. The output is written to a temporary
folder next to ``--out`` and renamed at the end: a failure leaves no partial output.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

CHUNK_FRAMES = 100


def _log(msg: str) -> None:
    print(f"[demos] {msg}", file=sys.stderr, flush=True)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m maniflow_envs.demos",
        description="Generate scripted-expert MetaWorld v3 demos (DP3 point clouds) as zarr.",
    )
    p.add_argument("--task", required=True, help="MetaWorld v3 task, e.g. button-press")
    p.add_argument("--episodes", type=int, default=10, help="successful episodes to keep")
    p.add_argument("--seed", type=int, default=0, help="seed of the first attempt")
    p.add_argument("--out", required=True, help="output .zarr directory")
    p.add_argument("--max-steps", type=int, default=200, help="episode length (DP3: 200)")
    p.add_argument("--rgb", action="store_true", help="xyz+rgb points (6 channels; slow render)")
    p.add_argument("--num-points", type=int, default=512)
    p.add_argument("--image-size", type=int, default=None,
                   help="record N x N RGB camera images (data/img, uint8) instead of point clouds "
                        "(the authors' image configs use 84)")
    p.add_argument("--max-attempts", type=int, default=None,
                   help="give up after this many attempts (default 5*episodes+10)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    p.add_argument("--depth", action="store_true",
                   help="also record the camera's metric depth frames as data/depth (T, 128, 128) "
                        "f32, and the camera (intrinsics, extrinsics) as the root attribute "
                        "`depth_camera`, a maniflow features.<name>.camera table")
    p.add_argument("--instruction", default=None,
                   help="instruction of every episode, stored as the root attribute "
                        "`instruction` (default: the task name, as the authors' multi-task "
                        "MetaWorld policies read it)")
    return p.parse_args(argv)


def generate(args: argparse.Namespace) -> dict:
    import numpy as np
    import zarr
    from numcodecs import Blosc

    from .metaworld_pc import MetaWorldPointCloudEnv, normalize_task

    task = normalize_task(args.task)  # ValueError lists valid names
    if args.episodes <= 0:
        raise ValueError(f"--episodes must be > 0 (got {args.episodes})")
    if args.max_steps <= 0:
        raise ValueError(f"--max-steps must be > 0 (got {args.max_steps})")
    if args.num_points <= 0:
        raise ValueError(f"--num-points must be > 0 (got {args.num_points})")
    max_attempts = args.max_attempts if args.max_attempts is not None else 5 * args.episodes + 10
    if max_attempts < args.episodes:
        raise ValueError(f"--max-attempts ({max_attempts}) < --episodes ({args.episodes})")
    out = Path(args.out).resolve()
    if out.exists() and not args.overwrite:
        raise FileExistsError(f"{out} exists (use --overwrite to replace it)")

    if args.image_size is not None and args.image_size <= 0:
        raise ValueError(f"--image-size must be > 0 (got {args.image_size})")
    image = args.image_size is not None
    visual = "image" if image else "point_cloud"
    if args.depth and image:
        raise ValueError("--depth records the point-cloud camera's depth; not with --image-size")
    env = MetaWorldPointCloudEnv(task, num_points=args.num_points, use_rgb=args.rgb,
                                 with_camera=not image, rgb_image=args.image_size,
                                 depth=args.depth)
    depths: list = []
    if args.max_steps > env.max_path_length:
        env.close()
        raise ValueError(f"--max-steps must be <= {env.max_path_length} (MetaWorld max_path_length)")
    pcs, states, fulls, actions, ends, kept_seeds, failed_seeds = [], [], [], [], [], [], []
    total = 0
    pc_time = 0.0
    t_start = time.perf_counter()
    try:
        attempt = 0
        while len(ends) < args.episodes:
            if attempt >= max_attempts:
                raise RuntimeError(
                    f"expert for {task} succeeded in only {len(ends)} of {attempt} attempts "
                    f"(seeds {args.seed}..{args.seed + attempt - 1}, {args.max_steps} steps each); "
                    f"need {args.episodes}: raise --max-attempts or --max-steps"
                )
            seed = args.seed + attempt
            attempt += 1
            t0 = time.perf_counter()
            obs = env.reset(seed)
            ep_pc, ep_st, ep_fs, ep_ac, ep_d = [], [], [], [], []
            first_success = None
            for t in range(args.max_steps):
                action = env.expert_action(obs["full_state"])
                ep_pc.append(obs[visual])
                if args.depth:
                    ep_d.append(obs["depth"])
                ep_st.append(obs["agent_pos"])
                ep_fs.append(obs["full_state"].astype(np.float32))
                ep_ac.append(action)
                # no rendering after the last step: that observation is never stored
                render = t + 1 < args.max_steps
                tp = time.perf_counter()
                obs, _r, _term, _trunc, info = env.step(action, render=render)
                if render:
                    pc_time += time.perf_counter() - tp
                if info["success"] and first_success is None:
                    first_success = t + 1
            dt = time.perf_counter() - t0
            k = len(ends) + 1
            if first_success is None:
                failed_seeds.append(seed)
                _log(f"attempt seed={seed}: no success in {args.max_steps} steps, discarded "
                     f"({dt:.1f} s)")
                continue
            total += args.max_steps
            ends.append(total)
            kept_seeds.append(seed)
            pcs += ep_pc
            depths += ep_d
            states += ep_st
            fulls += ep_fs
            actions += ep_ac
            _log(f"episode {k}/{args.episodes} seed={seed}: success (first at step "
                 f"{first_success}), steps {args.max_steps}, {dt:.1f} s")
        camera_table = env.camera.maniflow_camera() if args.depth else None
    finally:
        env.close()

    attempts = len(kept_seeds) + len(failed_seeds)
    arrays = {
        ("img" if image else "point_cloud"): (np.stack(pcs).astype(np.uint8) if image
                                              else np.stack(pcs).astype(np.float32)),
        "state": np.stack(states).astype(np.float32),
        "full_state": np.stack(fulls).astype(np.float32),
        "action": np.stack(actions).astype(np.float32),
    }
    if args.depth:
        arrays["depth"] = np.stack(depths).astype(np.float32)
    compressor = Blosc(cname="zstd", clevel=3, shuffle=Blosc.SHUFFLE)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        root = zarr.open_group(str(tmp), mode="w")
        data = root.create_group("data")
        meta = root.create_group("meta")
        for name, arr in arrays.items():
            data.create_dataset(name, data=arr, chunks=(CHUNK_FRAMES,) + arr.shape[1:],
                                dtype=arr.dtype, compressor=compressor)
        meta.create_dataset("episode_ends", data=np.asarray(ends, dtype=np.int64),
                            dtype="int64", compressor=compressor)
        root.attrs.update({
            "generator": "maniflow_envs.demos",
            "env": f"metaworld:{task}",
            "instruction": args.instruction or task,
            "episode_seeds": kept_seeds,
            "failed_seeds": failed_seeds,
            "max_steps": args.max_steps,
            "num_points": args.num_points,
            "point_channels": 6 if args.rgb else 3,
            "observation": visual,
            "image_size": args.image_size,
            "episode_convention": "fixed length max_steps, kept iff success at any step (DP3)",
        })
        if args.depth:
            root.attrs["depth_camera"] = camera_table
        if out.exists():  # --overwrite: swap in the new output, then delete the old one
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            os.rename(out, old / "x")
            os.rename(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    wall = time.perf_counter() - t_start
    return {
        "out": str(out),
        "env": f"metaworld:{task}",
        "episodes": len(ends),
        "frames": total,
        "attempts": attempts,
        "expert_success_rate": len(ends) / attempts,
        "episode_seeds": kept_seeds,
        "failed_seeds": failed_seeds,
        "wall_s": round(wall, 2),
        "step_plus_pointcloud_ms": round(1000 * pc_time / max(1, attempts * (args.max_steps - 1)), 2),
    }


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        summary = generate(args)
    except (ValueError, RuntimeError, FileExistsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(
        f"wrote {summary['out']}: {summary['episodes']} episodes, {summary['frames']} frames, "
        f"expert success {summary['episodes']}/{summary['attempts']} attempts, "
        f"{summary['wall_s']} s ({summary['step_plus_pointcloud_ms']} ms/step incl. point cloud)"
    )
    print(json.dumps(summary), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
