"""The background-inference control loop (maniflow_envs.robot_loop) against the Rust
`maniflow serve` (the parity fixture's policy: xyz clouds, 9-d state, chunks of 3 actions from
the observation on). A toy environment produces the observations: the loop's mechanics are
under test, not the policy's skill."""

import numpy as np
import pytest

from maniflow_envs.client import PolicyClient
from maniflow_envs.robot_loop import RobotLoop
from test_rust_server import guided_server, maniflow_bin, rust_server  # noqa: F401 - fixtures


class Drift:
    """A point that moves by each action (its first 3 entries), observed as a 512-point cloud
    around it and a 9-d state."""

    def __init__(self):
        self.pos = np.zeros(3, np.float32)

    def observe(self):
        cloud = self.pos + 0.01 * np.arange(512 * 3, dtype=np.float32).reshape(512, 3) % 1.0
        state = np.concatenate([self.pos, np.zeros(6, np.float32)])
        return {"point_cloud": cloud.astype(np.float32), "agent_pos": state.astype(np.float32)}

    def step(self, action):
        self.pos = (self.pos + 0.01 * np.asarray(action[:3], np.float32)).astype(np.float32)
        return self.observe()


def test_the_world_keeps_moving_while_the_server_computes(rust_server):  # noqa: F811
    env = Drift()
    with PolicyClient("127.0.0.1", rust_server) as client:
        assert client.metadata["chunk_length"] == 3
        loop = RobotLoop(client, hz=50.0, refill_at=1)
        r = loop.run(env, env.observe(), ticks=100)
    # The rate holds (a loaded CI machine may lose a little).
    assert r["achieved_hz"] > 40.0, r["achieved_hz"]
    chunks = r["chunks"]
    assert len(chunks) >= 20
    # Each chunk skips exactly the ticks that passed while it was computed, and asks again when
    # one action is left: the policy is asked from the observation the world had then.
    for c in chunks:
        assert c["skipped"] == c["arrived"] - c["asked"] >= 0
    # Every tick sent an action or was counted as starved.
    assert r["executed"] + r["starved_ticks"] == 100
    assert len(r["handover_jumps"]) <= len(chunks)


def test_a_server_without_whole_chunks_is_refused(fake_server_factory):
    with fake_server_factory("--mode", "zeros") as port:
        with PolicyClient("127.0.0.1", port) as client:
            del client.metadata["chunk_length"]
            with pytest.raises(ValueError, match="chunk_length"):
                RobotLoop(client, hz=10.0)
            with pytest.raises(ValueError, match="hz"):
                client.metadata["chunk_length"] = 16
                RobotLoop(client, hz=0.0)


def test_the_loop_sends_what_it_keeps_executing_as_the_committed_prefix(guided_server):  # noqa: F811
    env = Drift()
    with PolicyClient("127.0.0.1", guided_server) as client:
        with pytest.raises(ValueError, match="realtime_modes"):
            RobotLoop(client, hz=20.0, realtime="rtc-trained")
        sent = []
        infer = client.infer

        def spy(request):
            sent.append(request)
            return infer(request)

        client.infer = spy
        loop = RobotLoop(client, hz=20.0, refill_at=1, realtime="rtc-guided")
        r = loop.run(env, env.observe(), ticks=40)
    assert len(r["chunks"]) >= 5
    # Every request with a queue left carries it, and a delay no longer than it.
    with_prefix = [q for q in sent if "prev_actions" in q]
    assert len(with_prefix) >= len(sent) - 3
    for q in with_prefix:
        assert q["realtime"] == "rtc-guided" and q["prev_actions"].shape[1] == 4
        assert 0 <= q["delay"] <= q["prev_actions"].shape[0] <= 3

