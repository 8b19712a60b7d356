"""Rerun recordings written by `maniflow eval --record` and `maniflow data view`, read back
with Rerun's own reader (rerun-sdk, the version of the Rust `rerun` crate): the entities, the
number of steps and a few values are those the evaluation report and the dataset hold."""

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

rr_experimental = pytest.importorskip("rerun.experimental")
import rerun  # noqa: E402

from test_rust_server import maniflow_bin  # noqa: E402


def run(*args):
    p = subprocess.run([maniflow_bin(), *map(str, args)], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    return p


def chunks(path):
    """{entity path: [(timeline value or None, record batch)]} of the recording at `path`."""
    out = {}
    for c in rr_experimental.RrdReader(path).stream():
        out.setdefault(c.entity_path, []).append(c.to_record_batch())
    return out


def column(batches, timeline, component):
    """(timeline values, component values) of an entity's batches, sorted by time."""
    rows = []
    for b in batches:
        times = b.column(timeline).to_pylist() if timeline in b.schema.names else [None] * b.num_rows
        for t, v in zip(times, b.column(component).to_pylist()):
            rows.append((t, v))
    rows.sort(key=lambda r: (r[0] is None, r[0]))
    return [r[0] for r in rows], [r[1] for r in rows]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    run("demos", "--env", "sim:push", "--episodes", "4", "--out", d / "push.zarr")
    run("train", "--config", "sim", "--set", "train.epochs=1", "--data", d / "push.zarr", "--out", d / "run")
    return d


def test_eval_record_writes_what_the_episode_did(trained):
    d = trained
    rec = d / "recordings"
    run("eval", "--checkpoint", d / "run", "--env", "sim:push", "--episodes", "3", "--steps", "1",
        "--out", d / "report.json", "--record", rec, "--record-episodes", "2")
    report = json.loads((d / "report.json").read_text())
    files = sorted(rec.glob("*.rrd"))
    assert [f.name for f in files] == [f"episode_{i:03}_seed_{100000 + i}.rrd" for i in range(2)]
    assert sorted(p.name for p in rec.glob("*.gif")) == [f.with_suffix(".gif").name for f in files]
    assert not list(rec.glob("*.partial"))
    assert rerun.__version__ == "0.36.3"
    for i, f in enumerate(files):
        length = report["per_episode"][i]["length"]
        ent = chunks(f)
        for e in ["/observation/point_cloud", "/observation/agent_pos/0", "/action/0", "/action/1",
                  "/action/target", "/policy/chunk", "/policy/latency_ms", "/success", "/episode"]:
            assert e in ent, (e, sorted(ent))
        # One observation per step and after the last; one action per step.
        steps, clouds = column(ent["/observation/point_cloud"], "step", "Points3D:positions")
        assert steps == list(range(length + 1))
        assert all(len(c) == 256 and len(c[0]) == 3 for c in clouds)
        steps, a0 = column(ent["/action/0"], "step", "Scalars:scalars")
        assert steps == list(range(length))
        # The built-in sim's actions are end-effector targets: the target drawn for each step is
        # the action at the drawn height; the state after it moves towards it.
        _, targets = column(ent["/action/target"], "step", "Points3D:positions")
        _, a1 = column(ent["/action/1"], "step", "Scalars:scalars")
        for t, x, y in zip(targets, a0, a1):
            assert np.allclose(t[0], [x[0], y[0], 0.02], atol=1e-6)
        # A call per 3 executed actions (the sim preset: horizon 4, 2 observations), each chunk of
        # the 3 actions from the observation on drawn as one path.
        calls, lat = column(ent["/policy/latency_ms"], "step", "Scalars:scalars")
        assert calls[0] == 0 and all(b - a == 3 for a, b in zip(calls, calls[1:]))
        assert all(v[0] > 0 for v in lat)
        _, strips = column(ent["/policy/chunk"], "step", "LineStrips3D:strips")
        assert len(strips) == len(calls) and all(len(s[0]) == 3 for s in strips)
        # Success after the last step only, if the episode succeeded.
        _, success = column(ent["/success"], "step", "Scalars:scalars")
        assert len(success) == length
        assert [v[0] for v in success[:-1]] == [0.0] * (length - 1)
        assert success[-1][0] == float(report["per_episode"][i]["success"])


def test_an_unwritable_record_folder_keeps_the_report(trained, tmp_path):
    d = trained
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    out = tmp_path / "report.json"
    p = subprocess.run([maniflow_bin(), "eval", "--checkpoint", str(d / "run"), "--env", "sim:push",
                        "--episodes", "1", "--steps", "1", "--out", str(out), "--record", str(blocker / "rec")],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode != 0
    assert "--record" in p.stderr and str(blocker) in p.stderr and "report was written" in p.stderr, p.stderr
    assert json.loads(out.read_text())["episodes"] == 1


def test_data_view_writes_the_dataset_episodes(trained, tmp_path):
    d = trained
    out = tmp_path / "push.rrd"
    run("data", "view", d / "push.zarr", "--out", out, "--episodes", "1,3")
    ent = chunks(out)
    zarr = pytest.importorskip("zarr")
    z = zarr.open(str(d / "push.zarr"), "r")
    ends = list(z["meta/episode_ends"][:])
    actions = z["data/action"][:]
    for k in (1, 3):
        start, end = (ends[k - 1] if k else 0), ends[k]
        frames, cloud = column(ent[f"/episode_{k}/observation/point_cloud"], "frame", "Points3D:positions")
        assert frames == list(range(end - start))
        _, a0 = column(ent[f"/episode_{k}/action/0"], "frame", "Scalars:scalars")
        assert np.allclose([v[0] for v in a0], actions[start:end, 0], atol=1e-6)
        assert np.allclose(cloud[0], z["data/point_cloud"][start][:, :3], atol=1e-6)
    assert "/episode_0/action/0" not in ent
    # An episode beyond the dataset names it, and writes nothing.
    bad = tmp_path / "bad.rrd"
    p = subprocess.run([maniflow_bin(), "data", "view", str(d / "push.zarr"), "--out", str(bad), "--episodes", "9"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode != 0 and "episode 9" in p.stderr and "4 episodes" in p.stderr, p.stderr
    assert not bad.exists()


def test_metaworld_episodes_are_recorded_by_the_client(tmp_path, fake_server_factory):
    """The MetaWorld loop runs in Python, so its client records (maniflow_envs.recording) with
    the Rust recorder's entities: the hand's targets follow the actions (1/100 m per unit)."""
    import sys
    out, rec = tmp_path / "report.json", tmp_path / "rec"
    with fake_server_factory("--mode", "expert", "--task", "reach", "--seed", "1000") as port:
        p = subprocess.run([sys.executable, "-W", "ignore", "-m", "maniflow_envs.eval", "--task", "reach",
                            "--port", str(port), "--out", str(out), "--episodes", "2", "--seed", "1000",
                            "--max-steps", "60", "--record", str(rec), "--record-episodes", "1"],
                           capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    r = json.loads(out.read_text())
    assert [Path(f).name for f in r["recordings"]] == ["episode_000_seed_1000.rrd"]
    ent = chunks(rec / "episode_000_seed_1000.rrd")
    length = r["per_episode"][0]["length"]
    steps, _ = column(ent["/action/0"], "step", "Scalars:scalars")
    assert steps == list(range(length))
    _, hand = column(ent["/observation/agent_pos/0"], "step", "Scalars:scalars")
    _, a0 = column(ent["/action/0"], "step", "Scalars:scalars")
    _, target = column(ent["/action/target"], "step", "Points3D:positions")
    for t in range(length):
        assert abs(target[t][0][0] - (hand[t][0] + 0.01 * a0[t][0])) < 1e-5
    _, success = column(ent["/success"], "step", "Scalars:scalars")
    assert success[-1][0] == 1.0 and r["per_episode"][0]["success"]
    assert "/policy/chunk" in ent and "/observation/point_cloud" in ent
    # A folder that cannot be written: the report is still written, the exit status says so.
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with fake_server_factory("--mode", "zeros") as port:
        p = subprocess.run([sys.executable, "-W", "ignore", "-m", "maniflow_envs.eval", "--task", "reach",
                            "--port", str(port), "--out", str(out), "--episodes", "1", "--max-steps", "10",
                            "--record", str(blocker / "rec")], capture_output=True, text=True, timeout=300)
    assert p.returncode == 3 and "report was written" in p.stderr, p.stderr
    assert json.loads(out.read_text())["episodes"] == 1
