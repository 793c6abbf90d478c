"""The calibrate command front ends on simulated captures (``--sim``), through the files a
person keeps, and the PNG reports."""

import argparse
import shutil

import cv2
import numpy as np
import pytest

from space.calibfile import read_calibration, write_calibration
from space.calibration.commands import COMMANDS
from space.calibration.emitter import read_emitter
from space.calibration.radiometric import calibrate_radiometric
from space.calibration.report import figure2_png
from space.calibration.room import pose_errors
from space.calibration.sim_sessions import true_pose
from space.config import load_room
from space.sim.sessions import render_distance_series

pytestmark = pytest.mark.slow


def _run(name, *argv):
    parser = argparse.ArgumentParser()
    COMMANDS[name][1](parser)
    return COMMANDS[name][2](parser.parse_args([str(a) for a in argv]))


def _drawn(path) -> bool:
    image = cv2.imread(str(path))
    return image is not None and image.shape[0] > 100 and (image < 200).mean() > 0.005


@pytest.fixture
def room_copy(room_calibration, tmp_path):
    root = tmp_path / "room"
    shutil.copytree(room_calibration.path.parent, root)
    return load_room(root / room_calibration.path.name)


def test_extrinsics_from_a_simulated_survey(room_copy, tmp_path, capsys):
    room = room_copy
    for cam in room.cameras:  # start from files without poses
        calib = read_calibration(cam.calibration)
        write_calibration(cam.calibration, calib.with_(extrinsics=None))
    frames = tmp_path / "survey"
    code = _run("extrinsics", "--config", room.path, "--frames", frames, "--sim",
                "--report", tmp_path / "report")  # fmt: skip
    assert code == 0
    assert (frames / "survey.csv").exists() and (frames / "frames.csv").exists()
    for cam in room.cameras:
        calib = read_calibration(cam.calibration)
        centre_m, angle_deg = pose_errors(calib.extrinsics, true_pose(cam))
        assert centre_m < 0.005 and angle_deg < 0.1
        assert calib.extrinsics_info["method"] == "survey"
        assert calib.response is not None and calib.falloff is not None  # other sections kept
    assert "sightings" in capsys.readouterr().out
    assert _drawn(tmp_path / "report" / "extrinsics_residuals.png")


def test_falloff_from_a_simulated_sweep(room_copy, tmp_path):
    cam = room_copy.cameras[0]
    before = read_calibration(cam.calibration)
    code = _run(
        "falloff", "--frames", tmp_path / "sweep", "--calibration", cam.calibration,
        "--sim", "--seed", 81, "--camera", cam.id, "--grid", "5x4", "--report",
        tmp_path / "report",
    )  # fmt: skip
    assert code == 0
    after = read_calibration(cam.calibration)
    theta = np.radians([10.0, 25.0, 40.0])
    assert after.falloff(theta) == pytest.approx(before.falloff(theta), rel=0.03)
    assert after.falloff_info["spots"] >= 20
    assert _drawn(tmp_path / "report" / "falloff.png")


def test_emitter_files_from_the_datasheet_and_from_a_sweep(room_copy, tmp_path):
    sheet = tmp_path / "datasheet.toml"
    assert _run("emitter", "--out", sheet, "--half-angle-deg", 60, "--name", "SFH") == 0
    assert read_emitter(sheet).source == "datasheet"
    swept = tmp_path / "swept.toml"
    cam = room_copy.cameras[0]
    code = _run("emitter", "--out", swept, "--frames", tmp_path / "sweep", "--sim",
                "--calibration", cam.calibration)  # fmt: skip
    assert code == 0
    emitter = read_emitter(swept)
    assert emitter.source == "calibrated"
    assert emitter.half_angle_deg == pytest.approx(60.0, abs=2.5)


def test_figure2_report(room_calibration, tmp_path):
    response = read_calibration(room_calibration.cameras[0].calibration).response
    bench = render_distance_series(
        tmp_path / "bench", "room", 82, (3.0, 5.0), (3.0, 7.0), (0.002, 0.004, 0.006),
        camera_id=room_calibration.cameras[0].id,
    )  # fmt: skip
    from space.frames import read_frame_folder

    result = calibrate_radiometric(read_frame_folder(bench), response)
    assert _drawn(figure2_png(tmp_path / "figure2.png", result, 5.0))
