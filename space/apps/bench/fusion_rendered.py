"""The fusion bench's rendered chain: simulated frames of the room's cameras, each on its own
clock phase, through their camera steps with calibration files from simulated sessions, then
the fusion node's step, scored against the trajectories.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
from collections import Counter
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from space.apps.bench.fusion_scoring import Frame, robot_truth, score_frames, single_windows
from space.config import RoomConfig, dump_room, load_room
from space.fusion.step import camera_models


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


def _render_camera(args: tuple[str, str, int, float, float, float]) -> list[Frame]:
    """Worker: one camera's observations through its camera step, on a simulated clock from
    ``start_ns``, rendering only while the camera is live (see :func:`single_windows`)."""
    from space.camera_step import make_step
    from space.sources.clock import SimulatedClock
    from space.sources.sim import SimFrameSource

    config, camera_id, start_ns, real_s, single_s, phase_s = args
    room = load_room(config)
    live = single_windows(room.camera_ids, real_s, single_s)
    clock = SimulatedClock(start_ns + round(phase_s * 1e9))
    source = SimFrameSource(room, camera_id, clock=clock)
    source.open()
    step = make_step(room, camera_id, adapt=True)
    period_ns = round(1e9 / (room.camera(camera_id).bracket.rate_hz or 25.0))
    end_ns = start_ns + round((real_s + single_s) * 1e9)
    next_ns = clock.now_ns()
    frames = []
    while next_ns < end_ns:
        clock.sleep_until(next_ns)
        next_ns += period_ns
        if not live(camera_id, (clock.now_ns() - start_ns) / 1e9):
            continue
        captures = source.capture_bracket(step.exposures_s)
        next_ns = max(next_ns, clock.now_ns())
        result = step.process(
            [c.image for c in captures],
            [c.exposure_s for c in captures],
            [c.timestamp_ns for c in captures],
        )
        obs = result.observation
        middle = min(captures, key=lambda c: abs(c.timestamp_ns - obs.timestamp_ns)).truth
        truth_px = {
            r: (px if seen else np.full(2, np.nan))
            for r, px, seen in zip(middle.robot_ids, middle.pixel_px, middle.in_image, strict=True)
        }
        frames.append(Frame(obs, truth_px))
    source.close()
    return frames


def run_real_chain(
    room: RoomConfig, workdir: Path, *, real_s: float, single_s: float, workers: int = 2
) -> dict[str, Any]:
    """Accuracy of the whole chain: rendered frames -> camera steps -> fusion."""
    calibrated = calibrated_room(room, workdir / "real")
    start_ns = 2_000 * 10**9
    jobs = [
        (str(calibrated.path), c.id, start_ns, real_s, single_s, 0.0071 * i)
        for i, c in enumerate(calibrated.cameras)
    ]
    spawn = multiprocessing.get_context("spawn")  # no forking of a process with Zenoh threads
    with ProcessPoolExecutor(max(1, workers), mp_context=spawn) as pool:
        per_camera = list(pool.map(_render_camera, jobs))
    return score_rendered(calibrated, [f for fs in per_camera for f in fs], real_s + single_s)


def score_rendered(room: RoomConfig, frames: Iterable[Frame], duration_s: float) -> dict[str, Any]:
    """:func:`score_frames` of frames rendered in ``room`` (any order; its robots'
    trajectories are the truth, its cameras' sources the camera centres) over ``duration_s``,
    with the spot flags seen and the brackets per second."""
    frames = sorted(frames, key=lambda f: f.obs.timestamp_ns)
    centres = {c.id: np.asarray(c.source.position_m, dtype=np.float64) for c in room.cameras}
    result = score_frames(room, camera_models(room), centres, robot_truth(room, 0.0), frames)
    flags = Counter(flag for f in frames for spot in f.obs.spots for flag in spot.flags)
    result["spot_flags"] = dict(sorted(flags.items()))
    result["brackets_per_s"] = len(frames) / duration_s
    return result
