"""Calibration sessions' spots are measured with the calibration's measurement settings: a file
fitted with the background left in E_r has its spots measured with the background left in
(the room's ambient light then adds its per-pixel slope to every spot's)."""

import numpy as np
import pytest

from space.calibfile import MeasureSettings, read_calibration
from space.calibration.observe import observe_folder
from space.calibration.room import BENCH_EXPOSURES_S
from space.calibration.sim_sessions import profile_of
from space.calibration.wand import observe_cameras
from space.errors import CalibrationError
from space.frames import read_frame_folder
from space.sim.sessions import render_distance_series
from space.spots import measure_bracket

pytestmark = pytest.mark.slow

ROI_PX = 40


@pytest.fixture(scope="module")
def bench(room_calibration, tmp_path_factory):
    """Two bench brackets of the room's first camera (room ambient light) and its calibration."""
    cam = room_calibration.cameras[0]
    path = render_distance_series(
        tmp_path_factory.mktemp("bench") / "frames", profile_of(cam), 6_060_001, (2.5, 4.5),
        (5.0,), BENCH_EXPOSURES_S, camera_id=cam.id,
    )  # fmt: skip
    return read_frame_folder(path), read_calibration(cam.calibration)


def test_spots_keep_the_background_when_the_calibration_did(bench):
    folder, calib = bench
    camera = calib.camera or folder.records[0].camera
    kept = MeasureSettings(roi_px=ROI_PX, subtract_background=False)
    removed = MeasureSettings(roi_px=ROI_PX, subtract_background=True)
    with_bg = {
        o.bracket: o for o in observe_cameras(folder, {camera: calib.with_(settings=kept)})[0]
    }
    without = {o.bracket: o for o in observe_folder(folder, calib.response, settings=removed)[0]}
    assert sorted(with_bg) == sorted(without) == [0, 1]
    for (_, bracket), records in folder.brackets().items():
        t = np.array([r.exposure_s for r in records])
        spot = measure_bracket(
            [folder.load(r) for r in records], t, calib.response, reference_exposure_s=t.min(),
            roi_px=ROI_PX,
        ).spots[0]  # fmt: skip
        ambient = spot.border_slope  # the background's slope per pixel (linear units / s)
        assert ambient > 10 * spot.sigma_border_slope
        gained = with_bg[bracket].slope - without[bracket].slope
        assert gained == pytest.approx(ambient, rel=0.01)
        assert gained > 5 * without[bracket].sigma_slope


def test_roi_given_twice_is_refused(bench):
    folder, calib = bench
    with pytest.raises(CalibrationError, match="not both"):
        observe_folder(folder, calib.response, roi_px=ROI_PX, settings=MeasureSettings())
