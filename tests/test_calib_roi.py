"""Cameras calibrated with different ROIs: the room check and the wand-free extrinsics (in
code and through ``space calibrate extrinsics``) measure each camera's spots with its own
calibration's ROI, so its ranges keep their scale (E_r, and so the slope, scale with 1 / ROI
area)."""

import argparse
import re
import shutil

import numpy as np
import pytest

from space.calibfile import MeasureSettings, read_calibration, write_calibration
from space.calibration.check import check_room
from space.calibration.commands import add_extrinsics_arguments, run_extrinsics
from space.calibration.radiometric import calibrate_radiometric
from space.calibration.room import (
    BENCH_CURRENTS_MA,
    BENCH_DISTANCES_M,
    BENCH_EXPOSURES_S,
    ROOM_SETTINGS,
    SIM_EMITTER,
    pose_errors,
)
from space.calibration.sim_sessions import (
    floor_marks,
    profile_of,
    render_wand_session,
    true_pose,
    wand_path,
)
from space.calibration.wand import WandCamera, calibrate_wand, observe_cameras
from space.config import load_room
from space.frames import read_frame_folder
from space.sim.sessions import render_distance_series

pytestmark = pytest.mark.slow

ROI_PX = 100 if ROOM_SETTINGS.roi_px != 100 else 40  # the first camera's; the others' differ


@pytest.fixture(scope="module")
def room_at_40(room_calibration, tmp_path_factory):
    """A copy of the calibrated room whose first camera's k's were fitted over another ROI
    than the others' (a bench session of its own seed), its file saying so."""
    root = tmp_path_factory.mktemp("room-roi")
    shutil.copytree(room_calibration.path.parent, root, dirs_exist_ok=True)
    room = load_room(root / room_calibration.path.name)
    cam = room.cameras[0]
    calib = read_calibration(cam.calibration)
    bench = render_distance_series(
        root / "bench", profile_of(cam), 4_040_001, BENCH_DISTANCES_M, BENCH_CURRENTS_MA,
        BENCH_EXPOSURES_S, camera_id=cam.id,
    )  # fmt: skip
    settings = MeasureSettings(roi_px=ROI_PX)
    fit = calibrate_radiometric(read_frame_folder(bench), calib.response, settings)
    write_calibration(cam.calibration, calib.with_(radiometric=fit.model, settings=settings))
    return room


def test_check_measures_each_camera_with_its_calibrations_roi(room_at_40):
    room = room_at_40
    report = check_room(room)
    assert report.ok, report.lines()
    assert len(report.points) == 5
    first = room.cameras[0].id
    errors = [p.range_err_pct[first] for p in report.points if first in p.range_err_pct]
    assert len(errors) >= 3 and max(abs(e) for e in errors) < 2.5, errors
    assert report.summary()["range_pct"] < 2.5


def test_wand_ranges_keep_their_scale_with_per_camera_rois(room_at_40):
    room = room_at_40
    calibs = {c.id: read_calibration(c.calibration) for c in room.cameras}
    assert calibs[room.cameras[0].id].settings.roi_px == ROI_PX
    assert calibs[room.cameras[1].id].settings.roi_px == ROOM_SETTINGS.roi_px
    marks = floor_marks(room)
    positions = wand_path(room, 24, np.random.default_rng(81))
    folder = render_wand_session(room, None, positions, marks=marks, seed=82)
    observations, _ = observe_cameras(folder, calibs)
    # the first camera's slopes come from its own ROI: E_r is over 1 / area
    first = room.cameras[0].id
    room_px = ROOM_SETTINGS.roi_px
    as_others = {first: calibs[first].with_(settings=ROOM_SETTINGS)}
    other = {o.bracket: o.slope for o in observe_cameras(folder, as_others)[0]}
    ratios = [o.slope / other[o.bracket] for o in observations if o.camera == first and o.has_slope]
    assert len(ratios) >= 12
    assert np.median(ratios) == pytest.approx((room_px / ROI_PX) ** 2, rel=0.05)
    cameras = {
        c: WandCamera.from_info(k.intrinsics, k.radiometric, k.falloff, k.intrinsics_info)
        for c, k in calibs.items()
    }
    result = calibrate_wand(observations, cameras, marks, emitter=SIM_EMITTER)
    assert result.scale_ratio == pytest.approx(1.0, abs=0.005)
    assert all(0 < r < 0.06 for r in result.range_rms_rel.values()), result.range_rms_rel


def test_extrinsics_command_keeps_each_cameras_roi(room_at_40, tmp_path, capsys):
    """``space calibrate extrinsics --method wand`` measures through the same per-camera path."""
    root = tmp_path / "room"
    shutil.copytree(room_at_40.path.parent, root)
    room = load_room(root / room_at_40.path.name)
    parser = argparse.ArgumentParser()
    add_extrinsics_arguments(parser)
    args = parser.parse_args([
        "--config", str(room.path), "--frames", str(tmp_path / "wand"), "--method", "wand",
        "--sim", "--positions", "24", "--seed", "83",
    ])  # fmt: skip
    assert run_extrinsics(args) == 0
    out = capsys.readouterr().out
    ratio = float(re.search(r"radiometric scale = ([0-9.]+)", out).group(1))
    assert ratio == pytest.approx(1.0, abs=0.005), out
    range_pct = {
        m[0]: float(m[1]) for m in re.findall(r"^(\w+): centre .* range rms ([0-9.]+) %", out, re.M)
    }
    assert set(range_pct) == {c.id for c in room.cameras}, out
    assert all(r < 6 for r in range_pct.values()), range_pct  # each camera's E_r at its ROI
    for cam in room.cameras:
        calib = read_calibration(cam.calibration)
        assert calib.settings.roi_px == (ROI_PX if cam is room.cameras[0] else ROOM_SETTINGS.roi_px)
        centre_m, angle_deg = pose_errors(calib.extrinsics, true_pose(cam))
        assert centre_m < 0.02 and angle_deg < 0.05, (cam.id, centre_m, angle_deg)
