"""The fusion bench's throughput: spots per CPU second, pinned to one core, through the
tracker's association and update, the whole node path (decode, fuse, name, encode) and JSON
decode + encode alone; and the node path's parts per observation, run back to back in a loop
("hot": the interpreter's and the CPU's caches full of them), the floor of the same parts'
times inside the running node, where observations come apart and other processes run between;
and the same parts each after a pause as long as the node's idle time between observations.
"""

from __future__ import annotations

import math
import os
import statistics
import time
from collections.abc import Callable, Sequence
from typing import Any

from space.config import RoomConfig
from space.fusion.step import FusionStep, camera_models, spots_of
from space.fusion.tracker import Tracker
from space.messages import Observation, Position, decode, encode

PAUSE_S = 0.01  # the example room's node idles some 10 ms between observations
PAUSED_OBSERVATIONS = 300


class _OneCore:
    """Pin this process to one CPU while inside (where the platform allows it)."""

    def __enter__(self) -> _OneCore:
        self.previous = None
        if hasattr(os, "sched_getaffinity"):
            self.previous = os.sched_getaffinity(0)
            os.sched_setaffinity(0, {min(self.previous)})
        return self

    def __exit__(self, *exc: object) -> None:
        if self.previous is not None:
            os.sched_setaffinity(0, self.previous)


def _timed(work: Callable[[], object], repeats: int) -> tuple[float, float]:
    """Best CPU (thread time) and best wall time of ``repeats`` runs of ``work`` (s)."""
    cpu, wall = math.inf, math.inf
    for _ in range(repeats):
        c0, w0 = time.thread_time(), time.perf_counter()
        work()
        cpu = min(cpu, time.thread_time() - c0)
        wall = min(wall, time.perf_counter() - w0)
    return cpu, wall


def run_throughput(
    room: RoomConfig, traffic: Sequence[tuple[str, Observation]], *, repeats: int = 3
) -> dict[str, Any]:
    """Spots per second, on one core, through the tracker (association + update), the whole
    node path (decode, fuse, name, encode) and JSON decode + encode alone."""
    cameras = camera_models(room)
    observations = [obs for _, obs in traffic]
    first = FusionStep(room, cameras)
    spots = [spots_of(obs, first.levels_ma) for obs in observations]
    payloads = [encode(obs) for obs in observations]
    count = sum(len(s) for s in spots)
    config = first.engine.tracker.config

    def tracker() -> None:
        t = Tracker(cameras, config)
        for obs, s in zip(observations, spots, strict=True):
            t.update(obs.camera, obs.timestamp_ns, s)

    def node_path() -> None:
        step = FusionStep(room, cameras)
        for payload in payloads:
            for pos in step(decode(payload, Observation)):
                encode(pos)

    def codec() -> None:
        for payload in payloads:
            encode(decode(payload, Observation))

    def hot_parts(pause_s: float = 0.0, timed: int | None = None) -> dict[str, float]:
        """Per part, the p50 (ms) over the observations; with ``pause_s``, only ``timed`` of
        them, spread over the traffic, each after a pause of ``pause_s`` (the node's idle
        time between observations) and the others untimed, without one."""
        step, clock = FusionStep(room, cameras), time.perf_counter_ns
        stride = 1 if not pause_s or not timed else max(1, len(payloads) // timed)
        parts: dict[str, list[int]] = {"decode": [], "fuse": [], "publish": []}
        marks: list[int] = []  # the first position's making and its encoding's end

        def publish(position: Position) -> None:
            if marks:
                encode(position)
            else:
                marks.append(clock())
                encode(position)
                marks.append(clock())

        for index, payload in enumerate(payloads):
            timing = index % stride == 0
            if pause_s and timing:
                time.sleep(pause_s)
            t0 = clock()
            obs = decode(payload, Observation)
            t1 = clock()
            marks.clear()
            step(obs, publish)  # each position as the node puts it: as soon as it is made
            if not timing:
                continue
            parts["decode"].append(t1 - t0)
            if marks:
                parts["fuse"].append(marks[0] - t1)
                parts["publish"].append(marks[1] - marks[0])
        return {f"{k}_p50_ms": statistics.median(v) / 1e6 for k, v in parts.items() if v}

    out: dict[str, Any] = {"spots": count, "brackets": len(observations)}
    with _OneCore():
        for name, work in (("tracker", tracker), ("node_path", node_path), ("codec", codec)):
            cpu, wall = _timed(work, repeats)
            out[f"{name}_per_cpu_s"] = count / cpu
            out[f"{name}_per_wall_s"] = count / wall
        hot_parts()  # a first pass fills the caches
        out["hot"] = hot_parts()
        # What the same parts cost after the node's idle time between observations, in which
        # the machine's other work takes the CPU's caches and branch predictors from them.
        out["after_pause"] = {"pause_s": PAUSE_S, **hot_parts(PAUSE_S, PAUSED_OBSERVATIONS)}
    return out
