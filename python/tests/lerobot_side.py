"""Runs in .venv-lerobot (lerobot 0.4.4 from PyPI): the LeRobot side of the dataset tests.

    python lerobot_side.py write DIR EXPECTED.npz   # LeRobotDataset.create / add_frame / save_episode
    python lerobot_side.py decode DIR OUT.npz       # LeRobotDataset's own decoded frames and values
    python lerobot_side.py from-arrays IN.npz DIR   # episodes given as arrays -> LeRobot v3 dataset

Prints one JSON object on stdout.
"""

import json
import sys

import numpy as np

# Three episodes: the first two share the data and video files, the third starts new ones
# (file boundaries are set by size; the writer is told that every file is full after episode 2).
LENGTHS = [9, 7, 11]
H, W = 48, 64
FPS = 10
TASKS = ["push the block", "push the block", "open the drawer"]


def frame(ep: int, t: int) -> np.ndarray:
    """A smooth picture (compresses well, so codec error stays small): gradients that move."""
    y, x = np.mgrid[0:H, 0:W].astype(np.float32)
    r = 128 + 100 * np.sin((x + 3 * t) / 9.0 + ep)
    g = 128 + 100 * np.cos((y - 2 * t) / 7.0)
    b = np.full_like(x, 40 + 60 * ep)
    return np.clip(np.stack([r, g, b], -1), 0, 255).astype(np.uint8)


def write(root: str, expected: str) -> dict:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
        "observation.images.front": {"dtype": "video", "shape": (H, W, 3),
                                     "names": ["height", "width", "channels"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["dx", "dy"]},
    }
    ds = LeRobotDataset.create(repo_id="maniflow/peer-test", fps=FPS, features=features,
                               root=root, use_videos=True)
    rng = np.random.default_rng(0)
    states, actions, frames = [], [], []
    for ep, n in enumerate(LENGTHS):
        if ep == 2:
            # Every file counts as full from here: the third episode opens new data and video
            # files (LeRobot's own rollover, at a size of 0 MB).
            ds.meta.info["data_files_size_in_mb"] = 0
            ds.meta.info["video_files_size_in_mb"] = 0
        for t in range(n):
            s = rng.standard_normal(3).astype(np.float32)
            a = rng.standard_normal(2).astype(np.float32)
            img = frame(ep, t)
            ds.add_frame({"observation.state": s, "action": a, "observation.images.front": img,
                          "task": TASKS[ep]})
            states.append(s)
            actions.append(a)
            frames.append(img)
        ds.save_episode()
    ds.finalize()
    np.savez(expected, state=np.stack(states), action=np.stack(actions), frames=np.stack(frames),
             lengths=np.array(LENGTHS), tasks=np.array(TASKS))
    return {"ok": True, "frames": int(sum(LENGTHS))}


def decode(root: str, out: str) -> dict:
    """Every feature of every frame as LeRobotDataset returns it (cameras as uint8 [h, w, 3])."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("maniflow/peer-test", root=root)
    cameras = set(ds.meta.video_keys)
    keys = [k for k in ds.meta.features if k not in
            ("timestamp", "frame_index", "episode_index", "index", "task_index")]
    cols = {k: [] for k in keys}
    episodes, tasks = [], []
    for i in range(len(ds)):
        item = ds[i]
        for k in keys:
            v = item[k].numpy()
            if k in cameras:  # float [3, h, w] in [0, 1]
                v = np.round(v.transpose(1, 2, 0) * 255).astype(np.uint8)
            cols[k].append(v)
        episodes.append(int(item["episode_index"]))
        tasks.append(item["task"])
    arrays = {k: np.stack(v) for k, v in cols.items()}
    # The first names kept for the peer test of LeRobot-written data.
    alias = {"observation.state": "state", "action": "action", "observation.images.front": "frames"}
    arrays.update({alias[k]: v for k, v in arrays.items() if k in alias})
    np.savez(out, episode=np.array(episodes), tasks=np.array(tasks), **arrays)
    return {"ok": True, "frames": len(ds), "episodes": ds.meta.total_episodes,
            "features": {k: dict(ds.meta.features[k]) for k in keys}}


def from_arrays(npz: str, root: str) -> dict:
    """A LeRobot v3 dataset written by LeRobot's own code from arrays: `state` [T, D],
    `action` [T, A], `point_cloud` [T, N, 3], `ends` (cumulative), `fps`, `task`."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    z = np.load(npz)
    state, action, pc, ends = z["state"], z["action"], z["point_cloud"], z["ends"]
    features = {
        "observation.state": {"dtype": "float32", "shape": tuple(state.shape[1:]), "names": None},
        "observation.point_cloud": {"dtype": "float32", "shape": tuple(pc.shape[1:]), "names": None},
        "action": {"dtype": "float32", "shape": tuple(action.shape[1:]), "names": None},
    }
    ds = LeRobotDataset.create(repo_id="maniflow/sim-demos", fps=int(z["fps"]), features=features,
                               root=root, use_videos=False)
    start = 0
    for end in ends:
        for t in range(start, int(end)):
            ds.add_frame({"observation.state": state[t], "observation.point_cloud": pc[t],
                          "action": action[t], "task": str(z["task"])})
        ds.save_episode()
        start = int(end)
    ds.finalize()
    return {"ok": True, "episodes": len(ends), "frames": int(ends[-1])}


if __name__ == "__main__":
    cmd = sys.argv[1]
    fn = {"write": write, "decode": decode, "from-arrays": from_arrays}[cmd]
    print(json.dumps(fn(*sys.argv[2:])))
