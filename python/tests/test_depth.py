"""Depth-recorded MetaWorld demonstrations and a policy whose cloud the Rust side builds from
depth: `demos --depth` stores the camera's depth frames and its `depth_camera` table, a tiny
policy with that camera trains on them, and `maniflow eval --env metaworld:...` runs it
through the real client, which sends depth frames because the server's metadata says so."""

import json
import subprocess
import sys

import numpy as np
import zarr

from test_rust_server import maniflow_bin

TINY = """
name = "metaworld-depth-tiny"
[policy]
horizon = 4
n_obs_steps = 2
n_action_steps = 3
action_dim = 4
num_inference_steps = 2
[features.point_cloud]
kind = "point_cloud"
shape = [0, 3]
key = "depth"
[features.agent_pos]
kind = "low_dim"
shape = [9]
key = "state"
[encoder]
context_points = 16
output_dim = 32
state_mlp = [16, 16]
use_layernorm = true
final_norm = "layernorm"
crop_min = [-0.5, -1.5, -0.795]
crop_max = [1.0, -0.4, 100.0]
[model]
n_layer = 1
n_head = 2
n_emb = 32
time_embed_dim = 16
[data]
val_ratio = 0.0
[train]
batch_size = 16
epochs = 1
warmup_steps = 1
checkpoint_every = 1
"""


def camera_toml(cam: dict) -> str:
    rows = ", ".join("[" + ", ".join(repr(float(v)) for v in r) + "]" for r in cam["extrinsic"])
    lines = [f"{k} = {cam[k]!r}" for k in ("width", "height", "fx", "fy", "cx", "cy", "points")]
    return ("[features.point_cloud.camera]\n" + "\n".join(lines) +
            f'\ndepth_unit = "{cam["depth_unit"]}"\nextrinsic = [{rows}]\n')


def test_depth_demos_train_and_evaluate(tmp_path):
    out = tmp_path / "reach_depth.zarr"
    p = subprocess.run([sys.executable, "-W", "ignore", "-m", "maniflow_envs.demos", "--task", "reach",
                        "--episodes", "1", "--out", str(out), "--max-steps", "40", "--depth"],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    root = zarr.open_group(str(out), mode="r")
    depth = root["data"]["depth"][:]
    assert depth.shape == (40, 128, 128) and depth.dtype == np.float32
    assert 0.1 < float(depth[depth > 0].min()) and float(depth.max()) < 10  # metres, from znear on
    cam = dict(root.attrs["depth_camera"])
    assert cam["width"] == 128 and cam["depth_unit"] == "m" and cam["points"] == 512

    cfg = tmp_path / "depth.toml"
    cfg.write_text(TINY + camera_toml(cam))
    run = tmp_path / "run"
    p = subprocess.run([maniflow_bin(), "train", "--config", str(cfg), "--data", str(out),
                        "--out", str(run)], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr[-2000:]
    report = tmp_path / "report.json"
    p = subprocess.run([maniflow_bin(), "eval", "--checkpoint", str(run), "--env", "metaworld:reach",
                        "--episodes", "1", "--steps", "1", "--out", str(report)],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr[-3000:]
    r = json.loads(report.read_text())
    text = json.dumps(r)
    assert '"depth_cameras"' in text and '"point_cloud": [128, 128]' in text.replace("\n", ""), text[:2000]
