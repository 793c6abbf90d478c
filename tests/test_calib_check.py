"""``space calibrate check``: a calibrated room passes and its cameras agree; missing, stale
and inconsistent files are each named."""

import argparse
import os
import shutil
from dataclasses import replace

import pytest

from space.calibfile import read_calibration, write_calibration
from space.calibration.check import check_room
from space.calibration.commands import add_check_arguments, run_check
from space.config import dump_room, load_room

pytestmark = pytest.mark.slow


def test_calibrated_room_passes_and_cameras_agree(room_calibration):
    report = check_room(room_calibration)
    assert report.ok, report.lines()
    assert [f.level for f in report.findings] == ["ok"] * len(room_calibration.cameras)
    assert len(report.points) == 5
    figures = report.summary()
    assert figures["miss_mm"] < 3.0
    assert figures["reproj_px"] < 0.5
    assert figures["error_mm"] < 5.0
    assert figures["range_pct"] < 2.5
    assert any("agreement" in line for line in report.lines())


@pytest.fixture
def room_copy(room_calibration, tmp_path):
    root = tmp_path / "room"
    shutil.copytree(room_calibration.path.parent, root)
    return load_room(root / room_calibration.path.name)


def test_missing_stale_and_inconsistent_files_are_named(room_copy, capsys):
    room = room_copy
    cams = room.cameras
    cams[1].calibration.unlink()
    calib = read_calibration(cams[2].calibration)
    write_calibration(cams[2].calibration, calib.with_(falloff=None))
    smaller = replace(cams[3], resolution_px=(640, 512))
    dump_room(replace(room, cameras=(*cams[:3], smaller)), room.path)
    old = room.path.stat().st_mtime - 100
    os.utime(cams[0].calibration, (old, old))
    room = load_room(room.path)

    report = check_room(room, simulate=False)
    levels = {(f.camera, f.level) for f in report.findings}
    assert (cams[0].id, "stale") in levels
    assert (cams[1].id, "missing") in levels
    assert (cams[2].id, "missing") in levels
    assert (cams[3].id, "inconsistent") in levels
    text = "\n".join(report.lines())
    assert "no [falloff] section" in text and "640x512" in text
    assert not report.ok

    parser = argparse.ArgumentParser()
    add_check_arguments(parser)
    assert run_check(parser.parse_args(["--config", str(room.path), "--no-sim"])) == 1
    assert "does not exist" in capsys.readouterr().out
