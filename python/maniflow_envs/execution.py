"""How predicted chunks become executed actions when inference takes time (the Python side of
``maniflow::rollout::execution``; the same schedule and the same measures).

``sync``: the world waits while the policy computes. ``async``: the world keeps executing the
current chunk for ``delay`` control steps while the policy computes from the observation taken
when it was asked; the new chunk (the whole chunk from that observation on, ``full_chunk``
replies) then takes over at its action ``delay``. Each cycle executes ``horizon =
max(n_action_steps, delay)`` actions and needs ``horizon + delay <= chunk_length``.
``rtc-guided`` and ``rtc-trained`` run the async schedule and send the rest of the current chunk
as the committed prefix (``prev_actions``, ``delay``, ``realtime``), so that the new chunk
continues it (see ``committed_request``).
"""

from __future__ import annotations

import math

MODES = ("sync", "async", "rtc-guided", "rtc-trained")
REALTIME_MODES = ("rtc-guided", "rtc-trained")


def committed_request(chunk, nxt: int, delay: int, mode: str) -> dict:
    """The request fields of a chunk that continues ``chunk[nxt:]`` (the rest of the current
    chunk from the new observation's time on; its first ``delay`` run while the policy
    computes), in real-time mode ``mode``."""
    import numpy as np

    rest = np.ascontiguousarray(np.asarray(chunk, dtype=np.float32)[nxt:])
    return {"prev_actions": rest, "delay": int(delay), "realtime": mode}


class ChunkPlan:
    def __init__(self, mode: str, delay: int, chunk_length: int | None, n_action_steps: int) -> None:
        if mode not in MODES:
            raise ValueError(f"--execution {mode!r}: expected one of {', '.join(MODES)}")
        if delay < 0:
            raise ValueError(f"--delay must be >= 0 (got {delay})")
        self.mode, self.delay = mode, delay
        self.horizon = n_action_steps if mode == "sync" else max(n_action_steps, delay)
        if self.is_async:
            if chunk_length is None:
                raise ValueError(f"--execution {mode} needs a server that replies whole chunks "
                                 "(metadata `chunk_length`, request option `full_chunk`)")
            if self.horizon + delay > chunk_length:
                raise ValueError(
                    f"--delay {delay}: with {self.horizon} actions per cycle the chunks must hold "
                    f"at least {self.horizon + delay} actions from the observation on; the "
                    f"server's hold {chunk_length} (train with a longer policy.horizon or a "
                    f"shorter policy.n_action_steps)")

    @property
    def is_async(self) -> bool:
        return self.mode != "sync"

    def first_index(self, first_of_episode: bool) -> int:
        return self.delay if self.is_async and not first_of_episode else 0

    def waits(self, first_of_episode: bool) -> int:
        if not self.is_async or first_of_episode:
            return self.delay
        return 0


class Smoothness:
    """Handover jumps (Euclidean distance between the last action of the old chunk and the first
    of the new) and, per episode, the mean squared third difference of the executed actions."""

    def __init__(self) -> None:
        self.jumps: list[float] = []
        self.jerks: list[float] = []

    def handover(self, last, first) -> None:
        self.jumps.append(math.sqrt(sum((float(a) - float(b)) ** 2 for a, b in zip(last, first))))

    def episode(self, actions: list) -> None:
        if len(actions) < 4:
            return
        total = 0.0
        for t in range(3, len(actions)):
            for c in range(len(actions[t])):
                d = (float(actions[t][c]) - 3 * float(actions[t - 1][c])
                     + 3 * float(actions[t - 2][c]) - float(actions[t - 3][c]))
                total += d * d
        self.jerks.append(total / (len(actions) - 3))

    def report(self) -> dict:
        mean = lambda v: sum(v) / len(v) if v else 0.0  # noqa: E731
        return {"handovers": len(self.jumps), "mean_jump": mean(self.jumps),
                "max_jump": max(self.jumps, default=0.0), "mean_jerk": mean(self.jerks)}
