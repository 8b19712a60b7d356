"""A robot-side control loop for a policy server: actions at a fixed rate, inference in a
background thread (the shape of LeRobot's asynchronous inference).

The control thread sends one action every ``1 / hz`` seconds from a queue. When the queue has
run down to ``refill_at`` actions, it snapshots the observation history and a background thread
asks the server for the whole chunk from that observation on (``full_chunk``). The world keeps
moving while the policy computes. When the chunk arrives, ``k`` control ticks after it was
asked, its first ``k`` actions are already in the past: they are skipped and the rest replaces
the queue. The skip is what was measured, not an assumed delay. A tick with an empty queue
sends nothing (the robot holds its last target) and is counted as starved.

    loop = RobotLoop(client, hz=10.0, refill_at=2)
    report = loop.run(env, first_obs, ticks=200)

With ``realtime="rtc-trained"`` (or ``"rtc-guided"``, whichever the server's ``realtime_modes``
lists) every request after the first also sends the queue it will keep executing as the
committed prefix (``prev_actions``) and the number of them that will run before the reply
(``delay``): the given one, or the skip measured on the previous chunk (capped by the queue and
the metadata's ``max_delay``), so the new chunk continues the old one instead of jumping.

``env`` needs ``step(action) -> obs`` (a dict of the server's observation keys) and is called
from the control thread only.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from .eval import ObservationHistory, history_length


class RobotLoop:
    def __init__(self, client, hz: float, refill_at: int = 0, prompt: str | None = None,
                 keys: tuple = ("point_cloud", "agent_pos"), realtime: str | None = None,
                 delay: int | None = None) -> None:
        if not (hz > 0 and math.isfinite(hz)):
            raise ValueError(f"hz must be a positive rate (got {hz})")
        if refill_at < 0:
            raise ValueError(f"refill_at must be >= 0 (got {refill_at})")
        md = client.metadata
        if "chunk_length" not in md:
            raise ValueError("the server does not reply whole chunks (no `chunk_length` in its "
                             "metadata); a background-inference loop needs them")
        if realtime is not None and realtime not in md.get("realtime_modes", []):
            raise ValueError(f"realtime={realtime!r}: the server's policy supports "
                             f"{md.get('realtime_modes', [])} (metadata realtime_modes)")
        if delay is not None and delay < 0:
            raise ValueError(f"delay must be >= 0 (got {delay})")
        self.realtime, self.delay = realtime, delay
        self.max_delay = md.get("max_delay") if realtime == "rtc-trained" else None
        self.client, self.hz, self.refill_at, self.prompt = client, hz, refill_at, prompt
        self.keys = keys
        self.history = ObservationHistory(history_length(md), keys)

    def run(self, env, first_obs: dict, ticks: int) -> dict:
        """Runs ``ticks`` control ticks; returns what happened (see the keys below)."""
        self.history.reset(first_obs)
        queue: list = []
        slot: dict = {}          # the background thread's result: chunk, latency, error
        in_flight = None         # (thread, tick the observation was taken)
        chunks = []              # per chunk: asked at tick, arrived at tick, skipped, latency ms
        executed = []            # (tick, action)
        starved = 0
        jumps = []
        period = 1.0 / self.hz
        start = time.perf_counter()

        def ask(request: dict) -> None:
            t0 = time.perf_counter()
            try:
                reply = self.client.infer(request)
                slot["chunk"] = np.asarray(reply["actions"], dtype=np.float64)
            except Exception as e:  # noqa: BLE001 - raised in the control thread
                slot["error"] = e
            slot["latency_ms"] = (time.perf_counter() - t0) * 1e3

        for tick in range(ticks):
            # A chunk that arrived: its first (tick - asked) actions are in the past.
            if in_flight is not None and not in_flight[0].is_alive():
                thread, asked = in_flight
                in_flight = None
                if "error" in slot:
                    raise slot["error"]
                chunk = slot.pop("chunk")
                skip = tick - asked
                chunks.append({"asked": asked, "arrived": tick, "skipped": skip,
                               "latency_ms": slot.pop("latency_ms")})
                if skip < len(chunk):
                    if executed:
                        jumps.append(float(np.linalg.norm(chunk[skip] - executed[-1][1])))
                    queue = list(chunk[skip:])
            if in_flight is None and len(queue) <= self.refill_at:
                request = self.history.request()
                request["full_chunk"] = True
                if self.realtime is not None and queue:
                    request.update(self._committed(queue, chunks))
                if self.prompt is not None:
                    request["prompt"] = self.prompt
                thread = threading.Thread(target=ask, args=(request,), daemon=True)
                thread.start()
                in_flight = (thread, tick)
            if queue:
                action = queue.pop(0)
                obs = env.step(action)
                self.history.push(obs)
                executed.append((tick, action))
            else:
                starved += 1
            # Hold the rate: sleep to the next tick's start.
            wait = start + (tick + 1) * period - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
        if in_flight is not None:
            in_flight[0].join(timeout=10)
        if "error" in slot:
            raise slot["error"]
        wall = time.perf_counter() - start
        return {
            "ticks": ticks, "hz": self.hz, "achieved_hz": ticks / wall if wall > 0 else 0.0,
            "executed": len(executed), "starved_ticks": starved, "chunks": chunks,
            "handover_jumps": jumps, "actions": [(t, a.tolist()) for t, a in executed],
        }

    def _committed(self, queue: list, chunks: list) -> dict:
        """The committed prefix of a request: the queue (what runs from the observation's tick
        on) and the delay (given, else the skip of the last chunk), capped by both limits."""
        delay = self.delay if self.delay is not None else (chunks[-1]["skipped"] if chunks else 0)
        delay = min(delay, len(queue))
        if self.max_delay is not None:
            delay = min(delay, int(self.max_delay))
        return {"prev_actions": np.asarray(queue, dtype=np.float32), "delay": int(delay),
                "realtime": self.realtime}
