"""MetaWorld smoke tests: env, point-cloud pipeline, demo generation to zarr."""

import json
import subprocess
import sys

import numpy as np
import pytest
import zarr

from maniflow_envs import metaworld_pc as mpc


def run_module(mod, *args, timeout=120):
    return subprocess.run([sys.executable, "-W", "ignore", "-m", mod, *map(str, args)],
                          capture_output=True, text=True, timeout=timeout)


def test_task_names():
    names = mpc.task_names()
    assert len(names) == 50 and "button-press" in names and "reach" in names
    assert all(not n.endswith("-v3") for n in names)
    assert mpc.normalize_task("reach-v3") == "reach"
    with pytest.raises(ValueError, match="valid v3 tasks: assembly, basketball"):
        mpc.normalize_task("no-such-task")


def test_fps_matches_bruteforce():
    rng = np.random.default_rng(0)
    xyz = rng.standard_normal((300, 3))
    idx = mpc.farthest_point_sampling(xyz, 20)
    sel = [0]
    d = np.full(300, np.inf)
    for _ in range(19):
        d = np.minimum(d, ((xyz - xyz[sel[-1]]) ** 2).sum(1))
        sel.append(int(np.argmax(d)))
    assert idx.tolist() == sel
    padded = mpc.sample_points(xyz[:10], 16)
    assert padded.shape == (16, 3) and np.all(padded[10:] == 0) and np.all(padded[:10] == xyz[:10])


def test_env_seeded_and_point_cloud():
    with mpc.MetaWorldPointCloudEnv("button-press") as env:
        a = env.reset(7)
        b = env.reset(7)
        c = env.reset(8)
        assert np.array_equal(a["full_state"], b["full_state"])
        assert np.array_equal(a["point_cloud"], b["point_cloud"])
        assert not np.allclose(a["full_state"], c["full_state"])
        pc = a["point_cloud"]
        assert pc.shape == (512, 3) and pc.dtype == np.float32
        assert np.all(pc > mpc.CROP_MIN) and np.all(pc < mpc.CROP_MAX)  # no zero padding needed
        assert len(np.unique(pc, axis=0)) == 512
        assert a["agent_pos"].shape == (9,) and a["agent_pos"].dtype == np.float32
        np.testing.assert_allclose(a["agent_pos"][:3], a["full_state"][:3], atol=1e-6)
        assert a["full_state"].shape == (39,)
        # crop survivors in the range measured for the reference pipeline
        depth = env.camera.render_depth(env.env.data)
        cam = env.camera
        d = depth.reshape(-1).astype(np.float64)
        xyz = np.stack([cam._ray_x * d, cam._ray_y * d, d], 1) @ cam._A.T + cam._b
        n = int((np.all(xyz > mpc.CROP_MIN, 1) & np.all(xyz < mpc.CROP_MAX, 1)).sum())
        assert 2500 < n < 5500, n
        obs, _r, _te, _tr, info = env.step(env.expert_action())
        assert isinstance(info["success"], bool) and obs["point_cloud"].shape == (512, 3)


def test_demos_two_episodes(tmp_path):
    out = tmp_path / "reach.zarr"
    p = run_module("maniflow_envs.demos", "--task", "reach", "--episodes", 2, "--seed", 0,
                   "--out", out, "--max-steps", 60)
    assert p.returncode == 0, p.stderr
    assert "episode 2/2" in p.stderr
    root = zarr.open_group(str(out), mode="r")
    shapes = {"point_cloud": (120, 512, 3), "state": (120, 9), "full_state": (120, 39),
              "action": (120, 4)}
    for k, shape in shapes.items():
        a = root["data"][k]
        assert a.shape == shape and a.dtype == np.float32, k
        assert a.chunks[0] == 100 and a.chunks[1:] == shape[1:], k
        assert a.compressor.cname == "zstd" and a.compressor.clevel == 3 and a.compressor.shuffle == 1
    ends = root["meta"]["episode_ends"][:]
    assert ends.dtype == np.int64 and ends.tolist() == [60, 120]
    assert json.loads((out / ".zgroup").read_text())["zarr_format"] == 2
    st, fs = root["data"]["state"][:], root["data"]["full_state"][:]
    np.testing.assert_allclose(st[:, :3], fs[:, :3], atol=1e-6)
    assert root.attrs["env"] == "metaworld:reach" and len(root.attrs["episode_seeds"]) == 2
    # The instruction the authors' multi-task policies read: the task name.
    assert root.attrs["instruction"] == "reach"
    assert not [x for x in tmp_path.iterdir() if x.name.startswith(".")]  # no temp leftovers
    # existing output is refused without --overwrite
    p = run_module("maniflow_envs.demos", "--task", "reach", "--episodes", 1, "--out", out,
                   "--max-steps", 5)
    assert p.returncode != 0 and "exists" in p.stderr


def test_demos_errors(tmp_path):
    out = tmp_path / "x.zarr"
    p = run_module("maniflow_envs.demos", "--task", "bogus", "--episodes", 1, "--out", out)
    assert p.returncode != 0 and "valid v3 tasks" in p.stderr and "button-press," in p.stderr
    p = run_module("maniflow_envs.demos", "--task", "reach", "--episodes", 0, "--out", out)
    assert p.returncode != 0 and "--episodes must be > 0" in p.stderr
    # 5 steps never succeed: bounded retries, clear error, no partial output
    p = run_module("maniflow_envs.demos", "--task", "reach", "--episodes", 1, "--out", out,
                   "--max-steps", 5, "--max-attempts", 2)
    assert p.returncode != 0 and "succeeded in only 0 of 2 attempts" in p.stderr
    assert list(tmp_path.iterdir()) == []


def test_rgb_point_cloud():
    with mpc.MetaWorldPointCloudEnv("reach", use_rgb=True) as env:
        pc = env.reset(3)["point_cloud"]
    assert pc.shape == (512, 6) and pc.dtype == np.float32
    rgb = pc[:, 3:]
    assert rgb.min() >= 0 and rgb.max() <= 255 and np.all(rgb == np.round(rgb)) and rgb.max() > 0
    with mpc.MetaWorldPointCloudEnv("reach") as env:
        xyz = env.reset(3)["point_cloud"]
    np.testing.assert_array_equal(pc[:, :3], xyz)  # colour does not change the sampled xyz


def test_demos_images(tmp_path):
    """--image-size records the corner2 camera's RGB frames as uint8 data/img, no point cloud."""
    out = tmp_path / "reach_img.zarr"
    p = run_module("maniflow_envs.demos", "--task", "reach", "--episodes", 1, "--seed", 0,
                   "--out", out, "--max-steps", 60, "--image-size", 32)
    assert p.returncode == 0, p.stderr
    root = zarr.open_group(str(out), mode="r")
    img = root["data"]["img"]
    assert img.shape == (60, 32, 32, 3) and img.dtype == np.uint8
    assert "point_cloud" not in root["data"]
    frames = img[:]
    assert frames.std() > 5  # a real picture, not a constant
    assert root.attrs["observation"] == "image" and root.attrs["image_size"] == 32
    p = run_module("maniflow_envs.demos", "--task", "reach", "--episodes", 1, "--out",
                   tmp_path / "bad.zarr", "--max-steps", 5, "--image-size", 0)
    assert p.returncode != 0 and "--image-size" in p.stderr
