"""The fusion bench's rendered chain: simulated frames of the room's cameras, each on its own
clock phase, through their camera steps with calibration files from simulated sessions, then
the fusion node's step, scored against the trajectories.

Both pipelines run on the very same frames: per-frame observations (one per frame as it is
read out, :mod:`space.frame_step`) and bracket observations (one per bracket). Each is scored
for accuracy, positions per second per camera and the latency from capture to position
published: the sensor's part from the simulated clock (a frame's mid-exposure to the end of
its readout), the camera step's and the fusion step's as measured here (wall time). A
simulated camera cannot render in real time on a small machine, so this is the pipeline's
latency without the transport; :mod:`space.apps.bench.fusion_received` publishes the same
messages in real time over Zenoh to a fusion node process for capture -> position received.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from space.apps.bench.fusion_latency import _percentiles_ms, ratio
from space.apps.bench.fusion_scoring import Frame, robot_truth, score_frames, single_windows
from space.config import RoomConfig, dump_room, load_room
from space.fusion.step import FusionStep, camera_models
from space.messages import Observation, Position


def calibrated_room(room: RoomConfig, folder: Path) -> RoomConfig:
    """``room`` itself when every camera has its calibration file; otherwise ``room`` copied
    to ``folder`` with calibration files from simulated sessions (reused when there)."""
    from space.calibration.room import calibrate_room_sim

    if all(c.calibration.is_file() for c in room.cameras):
        return room
    folder.mkdir(parents=True, exist_ok=True)
    config = folder / "room.toml"
    cameras = tuple(
        dataclasses.replace(c, calibration=folder / "calibration" / f"{c.id}.toml")
        for c in room.cameras
    )
    calibrated = load_room(dump_room(dataclasses.replace(room, cameras=cameras), config))
    if not all(c.calibration.is_file() for c in calibrated.cameras):
        calibrate_room_sim(calibrated, None)
    return calibrated


@dataclass(frozen=True)
class Timed:
    """A rendered observation with its timing: the frame it became complete with was read
    out at ``ready_ns`` (the source's clock, the room's time), the camera step took
    ``compute_ns`` (wall time, measured) to turn it into the message, which the camera node
    published at ``published_ns``: after its readout and after the message before it (one
    step at a time, the camera reading out the next frames meanwhile). ``cpu_ns``: the step's
    CPU time on it (its own cost, without the time other work on the machine took)."""

    frame: Frame
    ready_ns: int
    compute_ns: int
    published_ns: int
    cpu_ns: int = 0


def _truth_px(truth) -> dict[str, np.ndarray]:
    return {
        r: (px if seen else np.full(2, np.nan))
        for r, px, seen in zip(truth.robot_ids, truth.pixel_px, truth.in_image, strict=True)
    }


def _render_camera(args: tuple[str, str, int, float, float, float]) -> dict[str, list[Timed]]:
    """Worker: one camera's frames, rendered frame by frame on a simulated clock from
    ``start_ns`` (only while the camera is live, see :func:`single_windows`), through both
    pipelines on the very same frames: the per-frame step (one message per frame as it is
    read out) and the bracket step (one per bracket, once its last frame is read out)."""
    from space.camera_step import make_step
    from space.frame_step import FrameStep
    from space.sources.clock import SimulatedClock
    from space.sources.sim import SimFrameSource

    config, camera_id, start_ns, real_s, single_s, phase_s = args
    room = load_room(config)
    live = single_windows(room.camera_ids, real_s, single_s)
    clock = SimulatedClock(start_ns + round(phase_s * 1e9))
    source = SimFrameSource(room, camera_id, clock=clock)
    source.open()
    step = make_step(room, camera_id, adapt=True)
    frames = FrameStep(make_step(room, camera_id, adapt=True))
    period_ns = round(1e9 / (room.camera(camera_id).bracket.rate_hz or 25.0))
    end_ns = start_ns + round((real_s + single_s) * 1e9)
    next_ns = clock.now_ns()
    out: dict[str, list[Timed]] = {"frame": [], "bracket": []}
    busy = {"frame": 0, "bracket": 0}  # when each pipeline's step is free again

    def timed(name: str, frame: Frame, ready_ns: int, took_ns: int, cpu_ns: int) -> None:
        busy[name] = max(busy[name], ready_ns) + took_ns
        out[name].append(Timed(frame, ready_ns, took_ns, busy[name], cpu_ns))

    while next_ns < end_ns:
        clock.sleep_until(next_ns)
        next_ns += period_ns
        if not live(camera_id, (clock.now_ns() - start_ns) / 1e9):
            continue
        sequence, exposures = frames.begin()
        captures = []
        for index, exposure in enumerate(exposures):
            capture = source.capture(exposure)
            ready_ns = clock.now_ns()  # the frame's readout is over
            captures.append(capture)
            began, cpu = time.perf_counter_ns(), time.process_time_ns()
            outcome = frames.frame(
                sequence, index, capture.image, capture.exposure_s, capture.timestamp_ns
            )
            took, cpu = time.perf_counter_ns() - began, time.process_time_ns() - cpu
            if outcome.observation is not None:
                truth = _truth_px(capture.truth)
                timed("frame", Frame(outcome.observation, truth), ready_ns, took, cpu)
        next_ns = max(next_ns, clock.now_ns())
        began, cpu = time.perf_counter_ns(), time.process_time_ns()
        result = step.process(
            [c.image for c in captures],
            [c.exposure_s for c in captures],
            [c.timestamp_ns for c in captures],
        )
        took, cpu = time.perf_counter_ns() - began, time.process_time_ns() - cpu
        obs = result.observation
        middle = min(captures, key=lambda c: abs(c.timestamp_ns - obs.timestamp_ns)).truth
        timed("bracket", Frame(obs, _truth_px(middle)), clock.now_ns(), took, cpu)
    source.close()
    return out


PIPELINES = ("frame", "bracket")


def run_real_chain(
    room: RoomConfig,
    workdir: Path,
    *,
    real_s: float,
    single_s: float,
    workers: int = 2,
    received_s: float = 0.0,
    step_time: str = "cpu",
) -> dict[str, Any]:
    """Accuracy and timing of the whole chain: rendered frames -> camera steps -> fusion,
    through the per-frame and the bracket pipelines on the same frames. The top level holds
    the figures of the pipeline the room's cameras are configured for (``observations``),
    ``pipelines`` both with the camera steps' times measured here (on a machine loaded by
    other work a step can take many times its own time, and four messages a bracket then
    queue), ``pipelines_on_time`` both with every message published as its last frame is read
    out, ``comparison`` the per-frame pipeline's against the bracket's; ``received`` (when
    ``received_s`` > 0) both pipelines' first ``received_s`` of messages published in real
    time over Zenoh to a fusion node process and a subscriber
    (:func:`space.apps.bench.fusion_received.run_received`, the camera step's ``step_time``).
    """
    calibrated = calibrated_room(room, workdir / "real")
    start_ns = 2_000 * 10**9
    jobs = [
        (str(calibrated.path), c.id, start_ns, real_s, single_s, 0.0071 * i)
        for i, c in enumerate(calibrated.cameras)
    ]
    spawn = multiprocessing.get_context("spawn")  # no forking of a process with Zenoh threads
    with ProcessPoolExecutor(max(1, workers), mp_context=spawn) as pool:
        per_camera = list(pool.map(_render_camera, jobs))
    duration_s = real_s + single_s
    pipelines = {
        name: score_timed(calibrated, [t for got in per_camera for t in got[name]], duration_s)
        for name in PIPELINES
    }
    on_time = {  # each message published as its frame is read out: no camera step's time
        name: score_timed(
            calibrated,
            [Timed(t.frame, t.ready_ns, 0, t.ready_ns) for got in per_camera for t in got[name]],
            duration_s,
        )
        for name in PIPELINES
    }
    chosen = calibrated.cameras[0].observations if calibrated.cameras else "frame"
    frame, bracket = pipelines["frame"], pipelines["bracket"]
    comparison = {
        "positions_ratio": ratio(frame["positions_per_s_per_camera"],
                                  bracket["positions_per_s_per_camera"]),
        "latency_published_p50_ms": {n: p["latency_published"]["p50_ms"]
                                     for n, p in pipelines.items()},
        "latency_published_p99_ms": {n: p["latency_published"]["p99_ms"]
                                     for n, p in pipelines.items()},
    }  # fmt: skip
    comparison["positions_ratio_on_time"] = ratio(
        on_time["frame"]["positions_per_s_per_camera"],
        on_time["bracket"]["positions_per_s_per_camera"],
    )
    received = None
    if received_s > 0:
        from space.apps.bench.fusion_received import run_received

        by_pipeline = {name: [got[name] for got in per_camera] for name in PIPELINES}
        received = run_received(
            calibrated, workdir, by_pipeline, duration_s=received_s, step_time=step_time
        )
    return {**pipelines[chosen], "pipeline": chosen, "pipelines": pipelines,
            "pipelines_on_time": on_time, "comparison": comparison,
            "received": received}  # fmt: skip


def score_timed(room: RoomConfig, timed: Iterable[Timed], duration_s: float) -> dict[str, Any]:
    """:func:`score_rendered` of one pipeline's messages fed to the fusion step in the order
    their camera nodes would publish them, with the latency from capture to each position
    published: the time from the capture time the position carries (its newest frame's
    mid-exposure) to the message's publication (frame read out, then the camera step's
    measured time, one message at a time) plus the fusion step's measured time on it; and the
    same without the camera step (``latency_published_sensor_and_fusion``), which on a
    machine loaded by other work can take many times its own time. The sensor's part
    (mid-exposure to the end of readout) and the two steps' are given apart."""
    ordered = sorted(timed, key=lambda t: t.published_ns)
    step = FusionStep(room, camera_models(room))
    latencies: list[float] = []
    unloaded: list[float] = []  # the same without the camera step's time
    fusion_ns: list[int] = []
    published = {id(t.frame.obs): t for t in ordered}
    free = [0]  # when the fusion step is free again

    def fuse(obs: Observation) -> list[Position]:
        began = time.perf_counter_ns()
        positions = step(obs)
        took = time.perf_counter_ns() - began
        fusion_ns.append(took)
        timed = published[id(obs)]
        free[0] = max(free[0], timed.published_ns) + took
        latencies.extend((free[0] - p.timestamp_ns) * 1e-9 for p in positions)
        unloaded.extend((timed.ready_ns + took - p.timestamp_ns) * 1e-9 for p in positions)
        return positions

    frames = [t.frame for t in ordered]
    result = score_rendered(room, frames, duration_s, step=fuse, published=ordered)
    sensor = [(t.ready_ns - t.frame.obs.timestamp_ns) * 1e-9 for t in ordered]
    camera = [t.compute_ns * 1e-9 for t in ordered]
    result["latency_published"] = _percentiles_ms(latencies)
    result["latency_published_sensor_and_fusion"] = _percentiles_ms(unloaded)
    result["latency_parts"] = {
        "sensor": _percentiles_ms(sensor),
        "camera_step": _percentiles_ms(camera),
        "fusion_step": _percentiles_ms([x * 1e-9 for x in fusion_ns]),
    }
    cameras = max(len(room.cameras), 1)
    result["positions_per_s_per_camera"] = result["positions"] / duration_s / cameras
    result["refused"] = dict(step.refused)
    return result


def score_rendered(
    room: RoomConfig,
    frames: Iterable[Frame],
    duration_s: float,
    *,
    step: Callable[[Observation], list[Position]] | None = None,
    published: Sequence[Timed] | None = None,
) -> dict[str, Any]:
    """:func:`score_frames` of frames rendered in ``room`` (its robots' trajectories are the
    truth, its cameras' sources the camera centres) over ``duration_s``, with the spot flags
    seen and the brackets per second. Frames go in capture-time order unless ``published``
    is given (then ``frames`` are fed as they come, the order their nodes publish them);
    ``step``: the fusion step to score (default: the room's)."""
    frames = list(frames)
    if published is None:
        frames.sort(key=lambda f: f.obs.timestamp_ns)
    centres = {c.id: np.asarray(c.source.position_m, dtype=np.float64) for c in room.cameras}
    result = score_frames(
        room, camera_models(room), centres, robot_truth(room, 0.0), frames, step=step
    )
    flags = Counter(flag for f in frames for spot in f.obs.spots for flag in spot.flags)
    result["spot_flags"] = dict(sorted(flags.items()))
    brackets = {(f.obs.camera, f.obs.sequence) for f in frames}
    result["brackets_per_s"] = len(brackets) / duration_s
    result["observations_per_s"] = len(frames) / duration_s
    return result
