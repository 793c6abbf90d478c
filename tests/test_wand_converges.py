"""The wand adjustment with the floor marks' scale reaches the noise on a wave: synthetic
sightings of the example room's cameras (their true poses and lens, centroids with 0.02 px
noise, no rendering), each step solved as tightly as :data:`LSMR_OPTIONS` says."""

from __future__ import annotations

import numpy as np
import pytest

from space.calibration.observe import SpotObservation
from space.calibration.sim_sessions import floor_marks, true_pose, wand_path
from space.calibration.wand import WandCamera, calibrate_wand
from space.config import EXAMPLE_ROOM, load_room
from space.geometry import Intrinsics
from space.offaxis import EmitterPattern
from space.sim import SimCamera

NOISE_PX = 0.02
POSITIONS = 200


def _sightings(room, lens: Intrinsics, points_m: np.ndarray, names: list[str], rng):
    out = []
    for cam in room.cameras:
        x = true_pose(cam).to_cam(points_m)
        px = lens.project_normalised(x[:, :2] / x[:, 2:3])
        px = px + NOISE_PX * rng.standard_normal(px.shape)
        inside = (x[:, 2] > 0.1) & np.all((px > 20) & (px < [lens.width - 20, lens.height - 20]), 1)
        for b in np.nonzero(inside)[0]:
            extra = {"point": names[b]} if names[b] else {}
            u, v = px[b]
            t_ns = int(b) * 100_000_000
            out.append(SpotObservation(cam.id, int(b), t_ns, 5.0, u, v, NOISE_PX, np.nan, np.nan,
                                       (), None, extra))  # fmt: skip
    return out


@pytest.fixture(scope="module")
def solved():
    room = load_room(EXAMPLE_ROOM)
    lens = SimCamera("room").true_intrinsics
    rng = np.random.default_rng(5)
    marks = floor_marks(room)
    wave = wand_path(room, POSITIONS, rng)
    points = np.concatenate([wave, np.array(list(marks.values()))])
    names = [""] * len(wave) + list(marks)
    observations = _sightings(room, lens, points, names, rng)
    # the board calibration's lens, a little off, with its σ as the prior
    start = Intrinsics(lens.fx + 0.1, lens.fy - 0.1, lens.cx + 0.1, lens.cy - 0.1,
                       lens.distortion, lens.width, lens.height)  # fmt: skip
    sigma = (0.1, 0.1, 0.12, 0.1, 2e-4, 6e-4, 1.5e-5, 1.5e-5, 5e-4)
    cameras = {c.id: WandCamera(start, None, intrinsics_sigma=sigma) for c in room.cameras}
    result = calibrate_wand(observations, cameras, marks, emitter=EmitterPattern(1.0),
                            scale="floor", max_nfev=300)  # fmt: skip
    return room, lens, wave, result


def test_the_wave_reprojects_within_the_noise(solved):
    """Every camera's solved pose and lens put the wave where the true ones do, to a few
    times the centroid noise (the lens's prior is 0.1 px off)."""
    room, lens, wave, result = solved
    for cam in room.cameras:
        x = true_pose(cam).to_cam(wave)
        truth = lens.project_normalised(x[:, :2] / x[:, 2:3])
        k, pose = result.intrinsics[cam.id], result.poses[cam.id].pose
        xs = pose.to_cam(wave)
        got = k.project_normalised(xs[:, :2] / xs[:, 2:3])
        ok = x[:, 2] > 0.1
        rms_px = float(np.sqrt(np.mean(np.sum((got[ok] - truth[ok]) ** 2, axis=1))))
        assert rms_px < 5 * NOISE_PX, cam.id


def test_the_reprojection_rms_is_the_noise(solved):
    room, _, _, result = solved
    for cam in room.cameras:
        assert result.poses[cam.id].rms_px < 1.6 * NOISE_PX, cam.id
