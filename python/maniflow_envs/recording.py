"""Rerun recordings of MetaWorld evaluation episodes (``python -m maniflow_envs.eval --record
DIR``; ``maniflow eval --env metaworld:TASK --record DIR`` passes it on), with the entity layout
of the Rust recorder (crates/maniflow-record) so that both open the same way:

  observation/point_cloud  Points3D (coloured when the cloud has RGB), or observation/image
  observation/agent_pos/i  Scalars per component
  action/i, action/target  the executed action; where it sends the hand (agent_pos[:3] + a[:3]/100)
  policy/chunk             the predicted chunk as a 3-D path from the hand
  policy/latency_ms        per policy call
  success                  after each action (0/1)
  episode, instruction, result  text

on the ``step`` timeline, one ``DIR/episode_<k>_seed_<s>.rrd`` per recorded episode (written as
``.rrd.partial``, renamed when the episode ends). A recording that fails (a folder that cannot be
written) keeps its error in ``error`` and records nothing more: the evaluation goes on."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

# MetaWorld moves the hand by action[:3] x action_scale (1/100 m) per step.
ACTION_SCALE = 0.01


class EpisodeRecorder:
    def __init__(self, folder: str, episodes: int, env: str) -> None:
        self.dir, self.episodes, self.env = Path(folder), episodes, env
        self.error: str | None = None
        self.recorded: list[Path] = []
        self._rec = None
        self._hand = None
        try:
            import rerun as rr  # noqa: F401 - checked here so that a missing package is named
        except ImportError as e:  # pragma: no cover - the venv installs it
            self.error = f"--record {folder}: the rerun-sdk package is missing ({e})"
            return
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
            probe = self.dir / ".maniflow-record-probe"
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as e:
            self.error = f"--record {folder}: cannot write in the recording folder: {e}"

    def _guard(self, f) -> None:
        if self._rec is None or self.error is not None:
            return
        try:
            f(self._rec)
        except Exception as e:  # noqa: BLE001 - any failure stops recording, not the evaluation
            self.error = f"--record {self.dir}: {e}"
            self._rec = None

    def episode_start(self, index: int, seed: int, instruction: str | None) -> None:
        if self.error is not None or index >= self.episodes:
            return
        import rerun as rr

        self._path = self.dir / f"episode_{index:03}_seed_{seed}.rrd"
        self._partial = self._path.with_suffix(".rrd.partial")
        try:
            rec = rr.RecordingStream("maniflow", recording_id=f"{self.env}-episode-{index}-seed-{seed}")
            rec.save(str(self._partial))
        except Exception as e:  # noqa: BLE001
            self.error = f"--record {self._partial}: {e}"
            return
        self._rec = rec
        self._index = index

        def start(r):
            r.log("episode", rr.TextDocument(f"{self.env}, episode {index}, seed {seed}"), static=True)
            if instruction:
                r.log("instruction", rr.TextDocument(instruction), static=True)
        self._guard(start)

    def observation(self, step: int, obs: dict) -> None:
        import rerun as rr

        def log(r):
            r.set_time("step", sequence=step)
            if "point_cloud" in obs:
                pc = np.asarray(obs["point_cloud"], np.float32)
                colors = None
                if pc.shape[1] >= 6:
                    rgb = pc[:, 3:6]
                    colors = np.clip(rgb if rgb.max() > 1.0 else rgb * 255.0, 0, 255).astype(np.uint8)
                r.log("observation/point_cloud", rr.Points3D(pc[:, :3], colors=colors, radii=0.004))
            if "image" in obs:
                r.log("observation/image", rr.Image(np.asarray(obs["image"], np.uint8)))
            pos = np.asarray(obs["agent_pos"], np.float64)
            for i, v in enumerate(pos):
                r.log(f"observation/agent_pos/{i}", rr.Scalars(float(v)))
            self._hand = pos[:3].copy()
        self._guard(log)

    def policy_call(self, step: int, chunk, latency_ms: float) -> None:
        import rerun as rr

        def log(r):
            r.set_time("step", sequence=step)
            r.log("policy/latency_ms", rr.Scalars(float(latency_ms)))
            if self._hand is not None:
                path = self._hand + ACTION_SCALE * np.cumsum(np.asarray(chunk, np.float64)[:, :3], axis=0)
                r.log("policy/chunk", rr.LineStrips3D([path], radii=0.003))
        self._guard(log)

    def action(self, step: int, action, success: bool) -> None:
        import rerun as rr

        def log(r):
            r.set_time("step", sequence=step)
            a = np.asarray(action, np.float64)
            for i, v in enumerate(a):
                r.log(f"action/{i}", rr.Scalars(float(v)))
            if self._hand is not None:
                r.log("action/target", rr.Points3D([self._hand + ACTION_SCALE * a[:3]], radii=0.008))
            r.set_time("step", sequence=step + 1)
            r.log("success", rr.Scalars(float(bool(success))))
        self._guard(log)

    def episode_end(self, index: int, success: bool, length: int, waited: int) -> None:
        import rerun as rr

        def end(r):
            outcome = "success" if success else "failure"
            r.log("result", rr.TextDocument(f"{self.env}: {outcome} after {length} steps ({waited} waited)"),
                  static=True)
            r.flush()
        self._guard(end)
        if self._rec is None:
            return
        self._rec.disconnect()
        self._rec = None
        try:
            os.replace(self._partial, self._path)
            self.recorded.append(self._path)
        except OSError as e:
            self.error = f"--record {self._path}: {e}"
