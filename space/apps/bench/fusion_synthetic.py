"""The fusion bench's synthetic part: synthetic observations of the room's cameras (projected
IREDs with noise, identity codes blinking, unsynchronised cameras), every camera and then one at
a time, scored against the trajectories; its traffic feeds the throughput and latency parts.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from space.apps.bench.fusion_scoring import Frame, robot_truth, score_frames, single_windows
from space.config import EXAMPLE_ROOM, RoomConfig, SimSource
from space.fusion.step import camera_models
from space.fusion.synthetic import room_cameras
from space.geometry import CameraModel, Pose
from space.messages import Observation

SYNTHETIC_START_S = 1000.0
# The rooms shipped with the package, by name: the example room and the hall (16 cameras on
# the walls and ceiling of 20 x 15 x 4 m, 12 robots).
ROOMS = {"example": EXAMPLE_ROOM, "hall": EXAMPLE_ROOM.with_name("hall.toml")}


def room_path(config: str | Path) -> Path:
    """A room TOML's path, or that of a room shipped with the package by name (``ROOMS``)."""
    return ROOMS.get(str(config), Path(config))


def synthetic_cameras(room: RoomConfig) -> dict[str, CameraModel] | None:
    """The synthetic cameras of a room whose every camera is simulated: each at its simulated
    pose (``position_m`` looking at ``look_at_m``) with the lenses of
    ``space.fusion.synthetic.room_cameras`` in turn (for the example room: exactly those four
    corner cameras). None for other rooms (space.apps.bench.recorder's corner cameras)."""
    if not all(isinstance(c.source, SimSource) for c in room.cameras):
        return None
    lenses = [m.intrinsics for m in room_cameras(room.size_m)]
    return {
        c.id: CameraModel(
            c.id,
            lenses[i % len(lenses)],
            Pose.look_at(c.source.position_m, c.source.look_at_m),
        )
        for i, c in enumerate(room.cameras)
    }


def synthetic_room(room: RoomConfig, folder: Path) -> RoomConfig:
    """``room`` with the synthetic cameras' calibration files (see space.apps.bench.recorder)."""
    from space.apps.bench.recorder import write_synthetic_room

    return write_synthetic_room(room, folder, synthetic_cameras(room))


def synthetic_observations(
    room: RoomConfig, cameras: Mapping[str, CameraModel], duration_s: float, seed: int
) -> list[tuple[str, Observation]]:
    """(key, observation) of ``duration_s`` of synthetic traffic, in capture-time order."""
    from space.apps.bench.recorder import synthetic_traffic

    traffic = synthetic_traffic(
        room, dict(cameras), duration_s=duration_s, seed=seed, start_s=SYNTHETIC_START_S
    )
    return [(key, obs) for key, obs, _ in traffic]


def run_synthetic(
    room: RoomConfig, workdir: Path, *, duration_s: float, single_s: float, seed: int
) -> tuple[dict[str, Any], RoomConfig, list[tuple[str, Observation]]]:
    """Accuracy on synthetic traffic; returns the score, the synthetic room and its traffic."""
    synth = synthetic_room(room, workdir / "synthetic")
    cameras = camera_models(synth)
    traffic = synthetic_observations(synth, cameras, duration_s + single_s, seed)
    truth_at = robot_truth(synth, SYNTHETIC_START_S)
    live = single_windows(synth.camera_ids, duration_s, single_s)
    start_ns = traffic[0][1].timestamp_ns
    frames = []
    for _, obs in traffic:
        if not live(obs.camera, (obs.timestamp_ns - start_ns) / 1e9):
            continue
        truth = truth_at(obs.timestamp_ns)
        camera = cameras[obs.camera]
        names = list(truth)
        pixels, visible = camera.project(np.array([truth[n] for n in names]))
        pixels[~visible] = np.nan
        frames.append(Frame(obs, dict(zip(names, pixels, strict=True))))
    centres = {c: m.centre_m for c, m in cameras.items()}
    return score_frames(synth, cameras, centres, truth_at, frames), synth, traffic
