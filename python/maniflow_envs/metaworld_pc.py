"""MetaWorld v3 single-task environments with the DP3 / ManiFlow point-cloud observation.

Environment (metaworld 3.x API):
  * ``ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE["<task>-v3-goal-observable"]``: goal visible in the 39-d
    state; ``_freeze_rand_vec = False`` and ``seeded_rand_vec = True`` so that a reset draws its
    object/goal placement from the env's ``np_random``. NOTE: metaworld 3.1.1's
    ``reset(seed=...)`` ignores its seed argument, so ``reset(seed)`` here calls
    ``env.seed(seed)`` and then ``env.reset()``: same seed -> identical episode.
  * ``reset(seed)`` -> obs dict; ``step(a)`` -> (obs dict, reward, terminated, truncated, info).

Observation (what DP3 produced with mujoco_py + Open3D, re-done in numpy with mujoco.Renderer):
  * ``point_cloud`` (512, 3) float32 xyz, or (512, 6) with ``use_rgb`` (xyz + rgb in 0..255):
      1. camera ``corner2`` with ``model.cam_pos[corner2] = [0.6, 0.295, 0.8]``,
         ``vis.map.znear = 0.1``, ``vis.map.zfar = 1.5``; 128 x 128 depth from ``mujoco.Renderer``
         (already metric and top row first: no mujoco_py linearisation or flip);
      2. back-projection in the Open3D pinhole convention (pixel (u, v), depth d ->
         ((u - cx) d / f, (v - cy) d / f, d)), f = 128 / (2 tan(fovy / 2)), c = (64, 64);
         pixels with d <= 0 or non-finite are dropped (as Open3D does);
      3. camera-to-world with the reference's quirk: the extrinsics of camera *index 0*
         (``topview``) rather than ``corner2``: R = cam_mat0[0] @ diag(1, -1, -1),
         t = body_pos[cam_bodyid[0]] (identity / zero in metaworld 3.1.1);
      4. the fixed rotation Rx(61.4 deg) @ Ry(-7 deg) applied as ``p @ M.T``;
      5. crop ``[-0.5, -1.5, -0.795] < xyz < [1, -0.4, 100]`` (strict);
      6. farthest point sampling to 512 points (start at index 0, as pytorch3d's
         ``sample_farthest_points`` without random start), zero-padded if fewer survive.
  * ``agent_pos`` (9,) float32: hand (end-effector body) position, then the
    ``rightEndEffector`` and ``leftEndEffector`` finger sites (DP3's ``get_robot_state``).
  * ``full_state`` (39,) float64: the raw MetaWorld observation (input of the scripted expert).

Actions are 4-d (dx, dy, dz, gripper).

The MuJoCo GL backend is chosen before mujoco is imported: ``MUJOCO_GL`` from the environment if
set, else the backend recorded by ``scripts/setup_python.sh`` in ``<venv>/maniflow_mujoco_gl``,
else ``egl``.
"""

from __future__ import annotations

import math
import os
import sys
from pathlib import Path


def _select_gl_backend() -> str:
    if "MUJOCO_GL" not in os.environ:
        backend = "egl"
        rec = Path(sys.prefix) / "maniflow_mujoco_gl"
        try:
            backend = rec.read_text().strip() or backend
        except OSError:
            pass
        os.environ["MUJOCO_GL"] = backend
    if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
        os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    return os.environ["MUJOCO_GL"]


MUJOCO_GL = _select_gl_backend()

import mujoco  # noqa: E402  (after the backend choice)
import numpy as np  # noqa: E402
from metaworld import env_dict as _env_dict  # noqa: E402
from metaworld.policies import ENV_POLICY_MAP  # noqa: E402

NUM_POINTS = 512
IMAGE_SIZE = 128
AGENT_POS_DIM = 9
FULL_STATE_DIM = 39
ACTION_DIM = 4
DEFAULT_MAX_STEPS = 200  # DP3 / ManiFlow episode length on MetaWorld

CAMERA = "corner2"
CAMERA_POS = (0.6, 0.295, 0.8)
ZNEAR, ZFAR = 0.1, 1.5
CROP_MIN = np.array([-0.5, -1.5, -0.795])
CROP_MAX = np.array([1.0, -0.4, 100.0])
_X_ANGLE, _Y_ANGLE = np.deg2rad(61.4), np.deg2rad(-7.0)
PC_TRANSFORM = np.array(
    [
        [1, 0, 0],
        [0, np.cos(_X_ANGLE), np.sin(_X_ANGLE)],
        [0, -np.sin(_X_ANGLE), np.cos(_X_ANGLE)],
    ]
) @ np.array(
    [
        [np.cos(_Y_ANGLE), 0, np.sin(_Y_ANGLE)],
        [0, 1, 0],
        [-np.sin(_Y_ANGLE), 0, np.cos(_Y_ANGLE)],
    ]
)
_FLIP_YZ = np.diag([1.0, -1.0, -1.0])  # quat2Mat([0, 1, 0, 0]) in the reference


def task_names() -> list[str]:
    """The 50 MetaWorld v3 task names without the ``-v3`` suffix, sorted."""
    return sorted(k[: -len("-v3")] for k in _env_dict.MT50_V3)


def normalize_task(name: str) -> str:
    """``"button-press"`` / ``"button-press-v3"`` / ``"metaworld:button-press"`` -> ``"button-press"``.

    Raises ``ValueError`` listing the valid names for anything else.
    """
    n = name.strip()
    if n.startswith("metaworld:"):
        n = n[len("metaworld:"):]
    for suffix in ("-v3-goal-observable", "-v3"):
        if n.endswith(suffix):
            n = n[: -len(suffix)]
    valid = task_names()
    if n not in valid:
        raise ValueError(
            f"unknown MetaWorld task {name!r}; valid v3 tasks: {', '.join(valid)}"
        )
    return n


def farthest_point_sampling(xyz: np.ndarray, k: int) -> np.ndarray:
    """Indices of ``k`` points chosen by farthest point sampling starting at index 0.

    Matches ``pytorch3d.ops.sample_farthest_points(random_start_point=False)``: each step takes
    the point with the largest squared distance to the selected set (first index on ties).
    Requires ``len(xyz) >= k``.
    """
    n = xyz.shape[0]
    if k > n:
        raise ValueError(f"cannot sample {k} of {n} points")
    x = np.ascontiguousarray(xyz[:, 0], dtype=np.float64)
    y = np.ascontiguousarray(xyz[:, 1], dtype=np.float64)
    z = np.ascontiguousarray(xyz[:, 2], dtype=np.float64)
    idx = np.empty(k, dtype=np.int64)
    idx[0] = 0
    dist = np.full(n, np.inf)
    tmp = np.empty(n)
    tmp2 = np.empty(n)
    j = 0
    for i in range(1, k):
        np.subtract(x, x[j], out=tmp)
        np.multiply(tmp, tmp, out=tmp2)
        np.subtract(y, y[j], out=tmp)
        tmp *= tmp
        tmp2 += tmp
        np.subtract(z, z[j], out=tmp)
        tmp *= tmp
        tmp2 += tmp
        np.minimum(dist, tmp2, out=dist)
        j = int(np.argmax(dist))
        idx[i] = j
    return idx


def sample_points(cloud: np.ndarray, num_points: int) -> np.ndarray:
    """FPS (on xyz) to ``num_points`` rows; zero-pad when there are not more points than that."""
    n, c = cloud.shape
    if n <= num_points:
        out = np.zeros((num_points, c), dtype=cloud.dtype)
        out[:n] = cloud
        return out
    return cloud[farthest_point_sampling(cloud[:, :3], num_points)]


class PointCloudCamera:
    """Depth (and optional colour) rendering + the DP3 back-projection/crop/FPS pipeline."""

    def __init__(
        self,
        model: "mujoco.MjModel",
        camera: str = CAMERA,
        image_size: int = IMAGE_SIZE,
        num_points: int = NUM_POINTS,
        use_rgb: bool = False,
        crop: bool = True,
    ) -> None:
        self.model = model
        self.camera = camera
        self.size = image_size
        self.num_points = num_points
        self.use_rgb = use_rgb
        self.crop = crop
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cam_id < 0:
            raise ValueError(f"camera {camera!r} not in the model")
        fovy = math.radians(float(model.cam_fovy[cam_id]))
        f = image_size / (2.0 * math.tan(fovy / 2.0))
        c = image_size / 2.0
        self._f, self._c = f, c
        v, u = np.meshgrid(np.arange(image_size), np.arange(image_size), indexing="ij")
        # per-pixel ray factors in row-major (top row first) order, Open3D convention
        self._ray_x = ((u - c) / f).reshape(-1)
        self._ray_y = ((v - c) / f).reshape(-1)
        # extrinsics quirk of the reference: camera index 0 (topview), not `camera`
        rot0 = np.asarray(model.cam_mat0[0], dtype=np.float64).reshape(3, 3)
        c2w_r = rot0 @ _FLIP_YZ
        c2w_t = np.asarray(model.body_pos[model.cam_bodyid[0]], dtype=np.float64)
        # fold camera-to-world and the fixed rotation into one affine map: p -> p @ A.T + b
        self._A = PC_TRANSFORM @ c2w_r
        self._b = PC_TRANSFORM @ c2w_t
        self._renderer: mujoco.Renderer | None = mujoco.Renderer(model, image_size, image_size)

    def render_depth(self, data: "mujoco.MjData") -> np.ndarray:
        r = self._renderer
        assert r is not None, "renderer closed"
        r.enable_depth_rendering()
        r.update_scene(data, camera=self.camera)
        depth = r.render()
        r.disable_depth_rendering()
        return depth

    def render_rgb(self, data: "mujoco.MjData") -> np.ndarray:
        r = self._renderer
        assert r is not None, "renderer closed"
        r.update_scene(data, camera=self.camera)
        return r.render()

    def maniflow_camera(self) -> dict:
        """This camera as a maniflow ``features.<name>.camera`` table: the pinhole intrinsics,
        depth in metres, and the camera-to-base transform that folds the reference's extrinsics
        and fixed rotation (``[A b; 0 0 0 1]``), so that maniflow's back-projection of a depth
        frame gives this client's cloud (before sampling)."""
        ext = np.eye(4)
        ext[:3, :3] = self._A
        ext[:3, 3] = self._b
        return {
            "width": self.size, "height": self.size, "fx": self._f, "fy": self._f,
            "cx": self._c, "cy": self._c, "depth_unit": "m",
            "extrinsic": [[float(v) for v in row] for row in ext],
            "points": self.num_points,
        }

    def cropped_from_depth(self, depth: np.ndarray, rgb: np.ndarray | None = None) -> np.ndarray:
        """Back-projection, extrinsics and crop of one depth frame: the cloud before sampling,
        (n, 3 or 6) float64."""
        d = depth.reshape(-1).astype(np.float64)
        valid = np.isfinite(d) & (d > 0)
        if not valid.all():
            d = d[valid]
        rx = self._ray_x if valid.all() else self._ray_x[valid]
        ry = self._ray_y if valid.all() else self._ray_y[valid]
        cam = np.stack([rx * d, ry * d, d], axis=1)
        xyz = cam @ self._A.T + self._b
        if rgb is not None:
            col = rgb.reshape(-1, 3).astype(np.float64)
            if not valid.all():
                col = col[valid]
            cloud = np.concatenate([xyz, col], axis=1)
        else:
            cloud = xyz
        if self.crop:
            keep = np.all(xyz > CROP_MIN, axis=1) & np.all(xyz < CROP_MAX, axis=1)
            cloud = cloud[keep]
        return cloud

    def cloud_from_depth(self, depth: np.ndarray, rgb: np.ndarray | None = None) -> np.ndarray:
        """Full pipeline after rendering: returns (num_points, 3 or 6) float32."""
        return sample_points(self.cropped_from_depth(depth, rgb), self.num_points).astype(np.float32)

    def __call__(self, data: "mujoco.MjData") -> np.ndarray:
        rgb = self.render_rgb(data) if self.use_rgb else None
        return self.cloud_from_depth(self.render_depth(data), rgb)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class MetaWorldPointCloudEnv:
    """One MetaWorld v3 task with DP3 point-cloud observations and seeded resets."""

    def __init__(
        self,
        task: str,
        num_points: int = NUM_POINTS,
        use_rgb: bool = False,
        image_size: int = IMAGE_SIZE,
        with_camera: bool = True,
        rgb_image: int | None = None,
        depth: bool = False,
    ) -> None:
        """``with_camera=False`` creates no depth renderer (state-only use, e.g. the fake
        server). ``rgb_image=n`` observes an ``image``: the ``corner2`` camera's ``n x n`` RGB
        frame (uint8, top row first, no shadows), instead of the point cloud. ``depth=True``
        also observes ``depth``: the camera's metric depth frame (float32, top row first) the
        cloud is made from; ``camera.maniflow_camera()`` describes it."""
        self.task = normalize_task(task)
        cls = _env_dict.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{self.task}-v3-goal-observable"]
        self.env = cls(seed=0)
        self.env._freeze_rand_vec = False
        self.env.seeded_rand_vec = True
        model = self.env.model
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA)
        model.cam_pos[cam_id] = CAMERA_POS  # the reference sets cam_pos[2], which is corner2
        model.vis.map.znear = ZNEAR
        model.vis.map.zfar = ZFAR
        self.max_path_length = int(self.env.max_path_length)
        self.num_points = num_points
        self.use_rgb = use_rgb
        self.channels = 6 if use_rgb else 3
        self.camera: PointCloudCamera | None = None
        if with_camera:
            self.camera = PointCloudCamera(
                model, CAMERA, image_size=image_size, num_points=num_points, use_rgb=use_rgb
            )
        self.depth = depth
        if depth and self.camera is None:
            raise ValueError("depth=True needs the depth camera (with_camera=True)")
        self.rgb_image_size = rgb_image
        self._rgb: "mujoco.Renderer | None" = None
        if rgb_image is not None:
            if rgb_image <= 0:
                raise ValueError(f"rgb_image must be a positive size, got {rgb_image}")
            self._rgb = mujoco.Renderer(model, rgb_image, rgb_image)
        self._expert = None
        self._last_full_state: np.ndarray | None = None
        self.steps = 0

    # -- observations -------------------------------------------------------------------------
    def agent_pos(self) -> np.ndarray:
        e = self.env
        return np.concatenate(
            [
                e.get_endeff_pos(),
                e._get_site_pos("rightEndEffector"),
                e._get_site_pos("leftEndEffector"),
            ]
        ).astype(np.float32)

    def point_cloud(self) -> np.ndarray:
        if self.camera is None:
            raise RuntimeError("environment was created with with_camera=False")
        return self.camera(self.env.data)

    def image(self) -> np.ndarray:
        """The ``corner2`` RGB frame, ``(n, n, 3)`` uint8 (``rgb_image=n``)."""
        if self._rgb is None:
            raise RuntimeError("environment was created without rgb_image")
        self._rgb.update_scene(self.env.data, camera=CAMERA)
        # Shadows cost ~85 ms of the ~105 ms of an RGB frame on llvmpipe (METAWORLD.md).
        self._rgb.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        return np.ascontiguousarray(self._rgb.render(), dtype=np.uint8)

    def _obs(self, full_state: np.ndarray, render: bool = True) -> dict:
        self._last_full_state = np.asarray(full_state, dtype=np.float64)
        obs = {"agent_pos": self.agent_pos(), "full_state": self._last_full_state}
        if render:
            if self._rgb is not None:
                obs["image"] = self.image()
            elif self.depth:
                depth = self.camera.render_depth(self.env.data)
                rgb = self.camera.render_rgb(self.env.data) if self.use_rgb else None
                obs["depth"] = np.ascontiguousarray(depth, dtype=np.float32)
                obs["point_cloud"] = self.camera.cloud_from_depth(depth, rgb)
            else:
                obs["point_cloud"] = self.point_cloud()
        return obs

    # -- control --------------------------------------------------------------------------------
    def reset(self, seed: int, render: bool = True) -> dict:
        # metaworld 3.1.1 ignores reset(seed=...): seed the env's np_random explicitly, which
        # (with seeded_rand_vec=True) determines the object/goal placement of this reset.
        self.env.seed(int(seed))
        full_state, _info = self.env.reset()
        self.steps = 0
        return self._obs(full_state, render)

    def step(self, action, render: bool = True):
        """Returns (obs, reward, terminated, truncated, info); ``info["success"]`` is a bool."""
        if self.steps >= self.max_path_length:
            raise RuntimeError(f"episode longer than max_path_length={self.max_path_length}")
        full_state, reward, terminated, truncated, info = self.env.step(
            np.asarray(action, dtype=np.float64)
        )
        self.steps += 1
        info = dict(info)
        info["success"] = bool(info.get("success", 0.0) > 0.5)
        return self._obs(full_state, render), float(reward), bool(terminated), bool(truncated), info

    def expert_action(self, full_state: np.ndarray | None = None) -> np.ndarray:
        """The scripted expert's (unclipped) action for ``full_state`` (default: current state)."""
        if self._expert is None:
            self._expert = ENV_POLICY_MAP[f"{self.task}-v3"]()
        s = self._last_full_state if full_state is None else full_state
        return np.asarray(self._expert.get_action(s), dtype=np.float32)

    def close(self) -> None:
        if self.camera is not None:
            self.camera.close()
        if self._rgb is not None:
            self._rgb.close()
            self._rgb = None
        try:
            self.env.close()
        except Exception:  # pragma: no cover - best effort
            pass

    def __enter__(self) -> "MetaWorldPointCloudEnv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _bench(argv=None) -> int:
    """``python -m maniflow_envs.metaworld_pc --task button-press --steps 100 [--rgb]``:
    per-stage timing of one expert episode (physics, render, back-projection+crop, FPS)."""
    import argparse
    import time

    p = argparse.ArgumentParser(prog="python -m maniflow_envs.metaworld_pc")
    p.add_argument("--task", default="button-press")
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rgb", action="store_true")
    a = p.parse_args(argv)
    t = {"physics": [], "render_depth": [], "render_rgb": [], "backproject_crop": [], "fps": [],
         "total": []}
    n_crop = []
    with MetaWorldPointCloudEnv(a.task, use_rgb=a.rgb) as env:
        obs = env.reset(a.seed, render=False)
        cam = env.camera
        for _ in range(min(a.steps, env.max_path_length)):
            t0 = time.perf_counter()
            obs, *_ = env.step(env.expert_action(obs["full_state"]), render=False)
            t1 = time.perf_counter()
            depth = cam.render_depth(env.env.data)
            t2 = time.perf_counter()
            rgb = cam.render_rgb(env.env.data) if a.rgb else None
            t3 = time.perf_counter()
            cam.crop = True
            d = depth.reshape(-1).astype(np.float64)
            xyz = np.stack([cam._ray_x * d, cam._ray_y * d, d], 1) @ cam._A.T + cam._b
            keep = np.all(xyz > CROP_MIN, 1) & np.all(xyz < CROP_MAX, 1)
            pts = xyz[keep]
            t4 = time.perf_counter()
            sample_points(pts, cam.num_points)
            t5 = time.perf_counter()
            cam.cloud_from_depth(depth, rgb)  # the real path, for the total
            t6 = time.perf_counter()
            n_crop.append(int(keep.sum()))
            for k, v in zip(t, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4,
                                (t1 - t0) + (t2 - t1) + (t3 - t2) + (t6 - t5))):
                t[k].append(v * 1000)
    print(f"MUJOCO_GL={MUJOCO_GL} task={a.task} steps={len(t['total'])} rgb={a.rgb}")
    for k, v in t.items():
        print(f"  {k:17s} median {np.median(v):7.2f} ms   mean {np.mean(v):7.2f} ms")
    print(f"  points after crop: min {min(n_crop)} median {int(np.median(n_crop))} max {max(n_crop)}")
    return 0


if __name__ == "__main__":
    sys.exit(_bench())
