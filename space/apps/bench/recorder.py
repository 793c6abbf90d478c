"""Synthetic room traffic for the recorder's tests and its memory bench.

:func:`write_synthetic_room` gives a room configuration four corner cameras whose calibration
files hold exactly the cameras the traffic is made with (``space.fusion.synthetic``: IREDs
projected with pixel and range noise, no images), so fusion can run on it.
:func:`publish_session` publishes what a running room would: every camera's observations, the
positions a fusion engine computes from them and, as a simulator would, the robots' truth.
:func:`bench_memory` records that traffic at the demo room's full rate for a few minutes and
samples the recorder process's resident memory.
"""

from __future__ import annotations

import dataclasses
import math
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from space.calibfile import CameraCalibration, write_calibration
from space.config import RoomConfig, dump_room, load_room
from space.fusion.step import FusionStep, camera_models
from space.fusion.synthetic import brackets, room_cameras
from space.geometry import CameraModel
from space.levels import room_levels_ma
from space.messages import (
    LevelRange,
    Observation,
    TruePosition,
    Truth,
    encode,
    observations_key,
    position_key,
    truth_key,
)
from space.messages import Spot as MessageSpot
from space.transport import LocalBus, Transport
from space.viz import Sinks

# ----------------------------------------------------------------------------- synthetic load

SYNTHETIC_SPAN_NS = 32_000_000  # a synthetic bracket's length (space.fusion.synthetic)


def synthetic_room_cameras(room: RoomConfig) -> dict[str, CameraModel]:
    """Four corner cameras of ``room``'s size (``space.fusion.synthetic.room_cameras``) under
    the room's first four camera ids."""
    models = room_cameras(room.size_m)
    return {
        cam.id: CameraModel(cam.id, m.intrinsics, m.pose)
        for cam, m in zip(room.cameras, models, strict=False)
    }


def synthetic_traffic(
    room: RoomConfig,
    cameras: dict[str, CameraModel],
    *,
    duration_s: float,
    seed: int = 0,
    rate_hz: float = 25.0,
    start_s: float = 1000.0,
    span_ns: int = SYNTHETIC_SPAN_NS,
) -> Iterator[tuple[str, Observation, dict[str, np.ndarray]]]:
    """Observations of the room's robots driving on their configured trajectories, seen by
    ``cameras`` (projected, with pixel and range noise; no images), in capture-time order:
    (key, observation, true IRED positions at its capture time). With current-level codes
    the IREDs never go dark and each spot carries its range at each level: the range at the
    level of the robot's bit then, scaled by sqrt(level / that level) for the other (eq. 5
    with k3 = 0). ``span_ns``: each bracket's span (its frames), shorter than the period
    between a camera's brackets."""
    rng = np.random.default_rng(seed)
    robots = {r.id: r for r in room.robots if r.trajectory is not None}
    trajectories = {name: (lambda t, r=r: r.position_m(t)) for name, r in robots.items()}
    codes = {name: r.identity_code for name, r in robots.items()}
    levels = room_levels_ma(room.robots)
    cycle_ns = room.fusion.identity_cycle_ns
    stream = brackets(
        list(cameras.values()),
        trajectories,
        duration_s=duration_s,
        rng=rng,
        rate_hz=rate_hz,
        codes=None if levels else codes,
        cycle_s=cycle_ns / 1e9,
        start_s=start_s,
    )
    sequences: dict[str, int] = {}
    for bracket in stream:
        model = cameras[bracket.camera_id]
        sequence = sequences[bracket.camera_id] = sequences.get(bracket.camera_id, -1) + 1
        spots = []
        for spot, name in zip(bracket.spots, bracket.truth_robot, strict=True):
            pixel = np.asarray(spot.pixel_px)[None, :]
            spots.append(
                MessageSpot(
                    u_px=spot.pixel_px[0],
                    v_px=spot.pixel_px[1],
                    sigma_px=spot.sigma_px,
                    ray_world=model.rays_world(pixel)[0],
                    theta_c_rad=model.off_axis_angle(pixel)[0],
                    slope=0.0,
                    slope_residual=0.0,
                    distance_m=spot.range_m,
                    sigma_m=spot.sigma_range_m,
                    current_ma=robots[name].current_ma,
                    levels=_level_ranges(
                        levels, robots[name].current_at_ma(bracket.timestamp_ns, cycle_ns), spot
                    ),
                )
            )
        obs = Observation(
            room=room.room,
            camera=bracket.camera_id,
            sequence=sequence,
            timestamp_ns=bracket.timestamp_ns,
            reference_exposure_s=0.002,
            exposures_s=(0.009, 0.010, 0.011),
            adapted=False,
            spots=tuple(spots),
            span_ns=span_ns,
        )
        t_s = bracket.timestamp_ns / 1e9 - start_s
        truth = {name: robot.position_m(t_s) for name, robot in robots.items()}
        yield observations_key(room.room, bracket.camera_id), obs, truth


def _level_ranges(levels, true_ma: float, spot) -> tuple[LevelRange, ...]:
    """A synthetic spot's range at each level (none without level codes or a range)."""
    if not levels or spot.range_m is None:
        return ()
    return tuple(
        LevelRange(
            level,
            spot.range_m * math.sqrt(level / true_ma),
            spot.sigma_range_m * math.sqrt(level / true_ma),
        )
        for level in levels
    )


def write_synthetic_room(
    room: RoomConfig, folder: str | Path, models: dict[str, CameraModel] | None = None
) -> RoomConfig:
    """``room`` with ``models`` (by default :func:`synthetic_room_cameras`) as its cameras'
    calibration files, written with its TOML under ``folder`` and loaded back from there."""
    folder = Path(folder)
    models = synthetic_room_cameras(room) if models is None else models
    cameras = []
    for cam in room.cameras[: len(models)]:
        path = folder / "calibration" / f"{cam.id}.toml"
        model = models[cam.id]
        write_calibration(
            path,
            CameraCalibration(camera=cam.id, intrinsics=model.intrinsics, extrinsics=model.pose),
        )
        cameras.append(dataclasses.replace(cam, calibration=path))
    return load_room(
        dump_room(dataclasses.replace(room, cameras=tuple(cameras)), folder / "room.toml")
    )


def truth_message(room: str, timestamp_ns: int, truth: dict[str, np.ndarray]) -> bytes:
    """A ``space.truth/1`` message: ``truth`` maps robot ids to their (3,) positions (m)."""
    robots = tuple(TruePosition(name, p) for name, p in truth.items())
    return encode(Truth(room, timestamp_ns, robots))


def publish_session(
    room: RoomConfig,
    transport: Transport,
    *,
    duration_s: float,
    seed: int = 0,
    truth: bool = True,
    pace: bool = False,
    stop: Callable[[], bool] = lambda: False,
) -> dict[str, int]:
    """Publish ``duration_s`` of synthetic traffic on ``transport``: observations, the
    positions a :class:`~space.apps.replay.FusionStep` computes from them, and truth. ``pace``:
    in real time (capture times mapped to the wall clock), otherwise as fast as possible.
    Returns the count of messages published by kind."""
    cameras = camera_models(room)
    fusion = FusionStep(room, cameras)
    counts = {"observations": 0, "positions": 0, "truth": 0}
    start_wall = time.monotonic()
    first_ns = None
    for key, obs, true_positions in synthetic_traffic(
        room, cameras, duration_s=duration_s, seed=seed
    ):
        if stop():
            break
        if pace:
            first_ns = obs.timestamp_ns if first_ns is None else first_ns
            wait = start_wall + (obs.timestamp_ns - first_ns) / 1e9 - time.monotonic()
            if wait > 0:
                time.sleep(wait)
        if truth:
            transport.publish(
                truth_key(room.room), truth_message(room.room, obs.timestamp_ns, true_positions)
            )
            counts["truth"] += 1
        transport.publish(key, encode(obs))
        counts["observations"] += 1
        for pos in fusion(obs):
            transport.publish(position_key(room.room, pos.robot), encode(pos))
            counts["positions"] += 1
    return counts


def _rss_mb() -> float:
    with open("/proc/self/status", encoding="ascii") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def bench_memory(
    room: RoomConfig,
    *,
    duration_s: float = 180.0,
    sample_s: float = 10.0,
    workdir: str | Path | None = None,
) -> dict[str, Any]:
    """Record ``duration_s`` of the demo room's traffic at its full rate (four cameras at
    25 brackets/s, the positions fused from them, truth) in real time into an .rrd file,
    flushed every second as ``space record`` does, sampling this process's resident memory
    every ``sample_s``. Not a test: it takes minutes. Returns the samples (s, MB), the
    messages recorded and dropped, the file size and the recorder's share of one core."""
    from space.nodes.recorder import Recorder
    from space.viz import Recording, scene_from_room

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(workdir) if workdir is not None else Path(tmp)
        synthetic = write_synthetic_room(room, folder)
        rrd = folder / "bench.rrd"
        bus = LocalBus()
        sinks = Sinks(rrd=rrd)
        recording = Recording(scene_from_room(synthetic), sinks)
        recorder = Recorder(synthetic, recording)
        recorder.start(bus)
        samples: list[tuple[float, float]] = []
        done = threading.Event()
        start = time.monotonic()

        def sample() -> None:  # flushing as the recorder does, sampling every sample_s
            next_sample = sample_s
            while not done.wait(sinks.flush_s):
                recording.flush()
                if time.monotonic() - start >= next_sample:
                    next_sample += sample_s
                    samples.append((round(time.monotonic() - start, 1), round(_rss_mb(), 1)))

        sampler = threading.Thread(target=sample, daemon=True)
        samples.append((0.0, round(_rss_mb(), 1)))
        sampler.start()
        counts = publish_session(synthetic, bus, duration_s=duration_s, pace=True)
        done.set()
        sampler.join()
        wall_s = time.monotonic() - start
        cpu_s = recorder.worker_cpu_s()
        stats = recorder.stop()
        recording.close(finalise=False)
        size_mb = rrd.stat().st_size / 2**20
    return {
        "duration_s": round(wall_s, 1),
        "published": counts,
        "recorded": stats.received,
        "dropped": stats.dropped,
        "rss_mb": samples,
        "rrd_mb": round(size_mb, 1),
        "recorder_core_share": round(cpu_s / wall_s, 3),
    }
