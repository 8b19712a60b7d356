"""LeRobot datasets, checked against LeRobot's own code (lerobot 0.4.4 in .venv-lerobot, run
through `lerobot_side.py`): a v3.0 dataset written by `LeRobotDataset.create` / `add_frame` /
`save_episode` (AV1 video, three episodes over two data files and two video files) is read by
`maniflow data inspect` and `maniflow data convert` with the same state and action values and
frames within codec tolerance of what LeRobot decodes; a v2.1 dataset (one parquet file and one
H.264 video per episode) reads too; bad datasets are refused with the file named; and a LeRobot
dataset of the built-in sim's demonstrations trains a policy that evaluates in the sim."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr

from test_rust_server import ROOT, maniflow_bin

HERE = Path(__file__).resolve().parent


def lerobot_python() -> str:
    p = os.environ.get("MANIFLOW_LEROBOT_PYTHON", str(ROOT / ".venv-lerobot/bin/python"))
    if not Path(p).exists():
        pytest.fail(f"{p} missing: run scripts/setup_python.sh (it creates .venv-lerobot)")
    return p


def lerobot(*args) -> dict:
    p = subprocess.run([lerobot_python(), str(HERE / "lerobot_side.py"), *map(str, args)],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


def maniflow(*args, ok=True) -> subprocess.CompletedProcess:
    p = subprocess.run([maniflow_bin(), *map(str, args)], capture_output=True, text=True)
    if ok:
        assert p.returncode == 0, p.stderr[-3000:]
    return p


@pytest.fixture(scope="module")
def peer(tmp_path_factory):
    d = tmp_path_factory.mktemp("lerobot")
    lerobot("write", d / "ds", d / "expected.npz")
    lerobot("decode", d / "ds", d / "decoded.npz")
    return d


def read_converted(zarr_path: Path) -> dict:
    root = zarr.open_group(str(zarr_path), mode="r")
    out = {k: root["data"][k][:] for k in root["data"].array_keys()}
    out["ends"] = root["meta"]["episode_ends"][:]
    out["attrs"] = dict(root.attrs)
    return out


def test_a_lerobot_v3_dataset_reads_as_lerobot_reads_it(peer):
    ds = peer / "ds"
    files = sorted(p.relative_to(ds).as_posix() for p in ds.rglob("*.parquet") if "data/" in p.as_posix())
    assert len(files) == 2, files  # the episodes span a data-file boundary
    assert len(list((ds / "videos").rglob("*.mp4"))) == 2
    info = maniflow("data", "inspect", ds).stdout
    assert "episodes: 3  frames: 27" in info, info
    assert "observation.state" in info and "observation.images.front" in info, info
    assert '"push the block": 2 episodes' in info and '"open the drawer": 1 episodes' in info, info

    out = peer / "converted.zarr"
    p = maniflow("data", "convert", ds, out)
    assert "frames/s" in p.stdout, p.stdout
    got = read_converted(out)
    want = np.load(peer / "expected.npz")
    lerobot_read = np.load(peer / "decoded.npz")
    assert got["ends"].tolist() == np.cumsum(want["lengths"]).tolist()
    np.testing.assert_array_equal(got["observation.state"], want["state"])
    np.testing.assert_array_equal(got["action"], want["action"])
    np.testing.assert_array_equal(got["observation.state"], lerobot_read["state"])
    frames = got["observation.images.front"]
    assert frames.shape == want["frames"].shape and frames.dtype == np.uint8
    # AV1 is lossy: against the frames written, a small mean error; against what LeRobot's
    # own decoder returns for the same file, nearly none.
    err_written = np.abs(frames.astype(float) - want["frames"]).mean()
    err_lerobot = np.abs(frames.astype(float) - lerobot_read["frames"]).mean()
    assert err_written < 6.0, err_written
    assert err_lerobot < 1.0, err_lerobot
    # The episodes' tasks are their instructions.
    attrs = got["attrs"]
    texts = attrs.get("episode_instructions") or [attrs.get("instruction")] * 3
    assert list(texts) == list(want["tasks"]), attrs


def write_v21(root: Path, episodes: list[np.ndarray]) -> None:
    """A LeRobot v2.1 dataset by hand: one parquet file and one H.264 video per episode."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    (root / "meta").mkdir(parents=True)
    total = sum(len(e) for e in episodes)
    h, w = episodes[0].shape[1:3]
    info = {
        "codebase_version": "v2.1", "fps": 10, "total_episodes": len(episodes),
        "total_frames": total, "chunks_size": 1000,
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": {
            "observation.state": {"dtype": "float32", "shape": [2], "names": None},
            "action": {"dtype": "float32", "shape": [2], "names": None},
            "observation.images.top": {"dtype": "video", "shape": [h, w, 3], "names": None},
            "timestamp": {"dtype": "float32", "shape": [1]},
            "frame_index": {"dtype": "int64", "shape": [1]},
            "episode_index": {"dtype": "int64", "shape": [1]},
            "index": {"dtype": "int64", "shape": [1]},
            "task_index": {"dtype": "int64", "shape": [1]},
        },
    }
    (root / "meta/info.json").write_text(json.dumps(info))
    (root / "meta/tasks.jsonl").write_text('{"task_index": 0, "task": "stack the cubes"}\n')
    index = 0
    for e, frames in enumerate(episodes):
        n = len(frames)
        state = np.arange(index, index + n, dtype=np.float32)[:, None] * np.array([1, -1], np.float32)
        table = pa.table({
            "observation.state": pa.array(list(state), type=pa.list_(pa.float32())),
            "action": pa.array(list(state * 2), type=pa.list_(pa.float32())),
            "timestamp": pa.array(np.arange(n, dtype=np.float32) / 10),
            "frame_index": pa.array(np.arange(n, dtype=np.int64)),
            "episode_index": pa.array(np.full(n, e, dtype=np.int64)),
            "index": pa.array(np.arange(index, index + n, dtype=np.int64)),
            "task_index": pa.array(np.zeros(n, dtype=np.int64)),
        })
        path = root / f"data/chunk-000/episode_{e:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
        video = root / f"videos/chunk-000/observation.images.top/episode_{e:06d}.mp4"
        video.parent.mkdir(parents=True, exist_ok=True)
        subprocess.run(["ffmpeg", "-v", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24",
                        "-s", f"{w}x{h}", "-r", "10", "-i", "-", "-c:v", "libx264",
                        "-pix_fmt", "yuv420p", "-crf", "10", str(video)],
                       input=frames.tobytes(), check=True)
        index += n


def smooth_frames(n: int, h: int = 32, w: int = 48, seed: int = 0) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    return np.stack([np.clip(np.stack([128 + 90 * np.sin((x + 4 * t + seed) / 8), 128 + 90 * np.cos(y / 6),
                                       np.full_like(x, 80.0)], -1), 0, 255).astype(np.uint8)
                     for t in range(n)])


def test_a_lerobot_v21_dataset_with_h264_reads(tmp_path):
    eps = [smooth_frames(6), smooth_frames(4, seed=5)]
    ds = tmp_path / "v21"
    write_v21(ds, eps)
    out = tmp_path / "v21.zarr"
    maniflow("data", "convert", ds, out)
    got = read_converted(out)
    assert got["ends"].tolist() == [6, 10]
    np.testing.assert_array_equal(got["observation.state"][:, 0], np.arange(10, dtype=np.float32))
    frames, want = got["observation.images.top"].astype(float), np.concatenate(eps).astype(float)
    err = np.abs(frames - want).mean()
    assert err < 6.0, err  # H.264 at yuv420p: the colours' chroma is subsampled
    # Every decoded frame is closest to the frame written at its index (none shifted).
    for i in range(len(want)):
        errs = [np.abs(frames[i] - want[j]).mean() for j in range(len(want))]
        assert int(np.argmin(errs)) == i, (i, errs)
    assert got["attrs"].get("instruction") == "stack the cubes", got["attrs"]


def test_bad_lerobot_datasets_are_refused_with_the_file_named(peer, tmp_path):
    def broken(name: str) -> Path:
        d = tmp_path / name
        shutil.copytree(peer / "ds", d)
        return d

    # A config that maps a feature the dataset does not have.
    cfg = tmp_path / "missing.toml"
    cfg.write_text((ROOT / "configs/tiny.toml").read_text().replace("agent_pos_dim = 3\n", "")
                   .replace("point_channels = 3\n", "") +
                   '\n[features.agent_pos]\nkind = "low_dim"\nshape = [3]\nkey = "observation.joints"\n'
                   '[features.front]\nkind = "rgb"\nshape = [48, 64, 3]\nkey = "observation.images.front"\n')
    p = maniflow("train", "--config", cfg, "--data", peer / "ds", "--out", tmp_path / "run", ok=False)
    assert p.returncode != 0 and "info.json" in p.stderr and "observation.joints" in p.stderr, p.stderr
    # A video file that is gone.
    d = broken("novideo")
    gone = sorted((d / "videos").rglob("*.mp4"))[-1]
    gone.unlink()
    p = maniflow("data", "convert", d, tmp_path / "x.zarr", ok=False)
    assert p.returncode != 0 and gone.name in p.stderr and "missing" in p.stderr, p.stderr
    assert not (tmp_path / "x.zarr").exists()
    # A video shorter than the parquet data says: the second file cut to its first 3 frames.
    d = broken("short")
    video = sorted((d / "videos").rglob("*.mp4"))[-1]
    subprocess.run(["ffmpeg", "-v", "error", "-y", "-i", str(video), "-frames:v", "3", "-c:v", "libx264",
                    str(video.with_suffix(".tmp.mp4"))], check=True)
    video.with_suffix(".tmp.mp4").replace(video)
    p = maniflow("data", "convert", d, tmp_path / "y.zarr", ok=False)
    assert p.returncode != 0 and "shorter" in p.stderr and video.name in p.stderr, p.stderr
    # Not a video at all (an unsupported or broken codec): ffmpeg's message, the file named.
    d = broken("garbage")
    video = sorted((d / "videos").rglob("*.mp4"))[0]
    video.write_bytes(b"\x00" * 4096)
    p = maniflow("data", "convert", d, tmp_path / "z.zarr", ok=False)
    assert p.returncode != 0 and "ffmpeg cannot decode" in p.stderr and video.name in p.stderr, p.stderr
    # The data_path template points nowhere (no parquet under data/).
    d = broken("nodata")
    shutil.rmtree(d / "data")
    p = maniflow("data", "inspect", d, ok=False)
    assert p.returncode != 0 and "data_path" in p.stderr, p.stderr
    # An info.json of an unknown version.
    d = broken("version")
    info = json.loads((d / "meta/info.json").read_text())
    info["codebase_version"] = "v1.6"
    (d / "meta/info.json").write_text(json.dumps(info))
    p = maniflow("data", "inspect", d, ok=False)
    assert p.returncode != 0 and "v1.6" in p.stderr and "v2.1 and v3.0" in p.stderr, p.stderr


def test_sim_demos_as_a_lerobot_dataset_train_a_policy_that_acts_in_the_sim(tmp_path):
    demos = tmp_path / "push.zarr"
    maniflow("demos", "--env", "sim:push", "--episodes", "12", "--out", demos)
    root = zarr.open_group(str(demos), mode="r")
    npz = tmp_path / "push.npz"
    np.savez(npz, state=root["data"]["state"][:], action=root["data"]["action"][:],
             point_cloud=root["data"]["point_cloud"][:], ends=root["meta"]["episode_ends"][:],
             fps=10, task="push the block to the goal")
    ds = tmp_path / "push_lerobot"
    lerobot("from-arrays", npz, ds)
    sim = (ROOT / "configs/sim.toml").read_text().replace("agent_pos_dim = 2\n", "").replace(
        "point_channels = 3\n", "")
    cfg = tmp_path / "sim_lerobot.toml"
    cfg.write_text(sim + '\n[features.point_cloud]\nkind = "point_cloud"\nshape = [0, 3]\n'
                   'key = "observation.point_cloud"\n'
                   '[features.agent_pos]\nkind = "low_dim"\nshape = [2]\nkey = "observation.state"\n')
    run = tmp_path / "run"
    maniflow("train", "--config", cfg, "--data", ds, "--out", run, "--set", "train.epochs=2")
    report = tmp_path / "eval.json"
    maniflow("eval", "--checkpoint", run, "--env", "sim:push", "--episodes", "3", "--steps", "2",
             "--out", report)
    r = json.loads(report.read_text())
    assert r["episodes"] == 3 and 0.0 <= r["success_rate"] <= 1.0, r


def test_maniflow_writes_lerobot_that_lerobot_reads(tmp_path):
    """`maniflow demos --format lerobot` and `maniflow data convert ZARR OUT` write v3.0 datasets
    that `LeRobotDataset` loads with the recorded values: episodes across data and video files,
    camera frames within codec tolerance, depth with its metadata and camera."""
    zarr_demos = tmp_path / "push.zarr"
    maniflow("demos", "--env", "sim:push", "--episodes", "3", "--modality", "image", "--out", zarr_demos)
    ref = read_converted(zarr_demos)
    # zarr -> LeRobot with a new file after 20 frames: 3 episodes over 2+ files.
    out = tmp_path / "push_lerobot"
    maniflow("data", "convert", zarr_demos, out, "--fps", "10", "--task", "push",
             "--frames-per-file", "20")
    assert len(list((out / "data").rglob("*.parquet"))) >= 2
    assert len(list((out / "videos").rglob("*.mp4"))) >= 2
    info = lerobot("decode", out, tmp_path / "decoded.npz")
    assert info["episodes"] == 3 and info["frames"] == len(ref["state"])
    got = np.load(tmp_path / "decoded.npz")
    np.testing.assert_array_equal(got["observation.state"], ref["state"])
    np.testing.assert_array_equal(got["action"], ref["action"])
    ends = np.flatnonzero(np.diff(got["episode"])) + 1
    assert ends.tolist() == ref["ends"][:-1].tolist()
    err = np.abs(got["observation.images.img"].astype(float) - ref["img"]).mean()
    assert err < 6.0, err
    assert set(got["tasks"].tolist()) == {"push"}
    # The same data through `demos --format lerobot`, and back to zarr with maniflow's reader.
    direct = tmp_path / "push_direct"
    maniflow("demos", "--env", "sim:push", "--episodes", "3", "--modality", "image",
             "--format", "lerobot", "--out", direct)
    back = tmp_path / "back.zarr"
    maniflow("data", "convert", direct, back)
    b = read_converted(back)
    np.testing.assert_array_equal(b["observation.state"], ref["state"])
    assert b["ends"].tolist() == ref["ends"].tolist()

    # Depth: a float array with LeRobot's depth metadata and the sim's camera.
    depth = tmp_path / "push_depth"
    maniflow("demos", "--env", "sim:push", "--episodes", "2", "--modality", "depth",
             "--format", "lerobot", "--out", depth)
    info = lerobot("decode", depth, tmp_path / "depth.npz")
    feat = info["features"]["observation.depth"]
    assert feat["shape"] == [72, 72] and feat["info"]["is_depth_map"] is True
    assert feat["info"]["unit"] == "m" and feat["info"]["camera"]["fx"] > 0, feat
    d = np.load(tmp_path / "depth.npz")["observation.depth"]
    zd = tmp_path / "push_depth.zarr"
    maniflow("demos", "--env", "sim:push", "--episodes", "2", "--modality", "depth", "--out", zd)
    np.testing.assert_array_equal(d, read_converted(zd)["depth"])
