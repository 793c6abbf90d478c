"""The wand-free method from detections another tool made: a simulated session of the example
room whose spot centroids are written as a detections CSV (what a lab's tracker would hand
over: pixels only, no slopes), then ``space calibrate extrinsics --method wand --detections``
with the scale from the surveyed floor marks or from a known distance between two IRED
positions. Compared with the simulator's true poses."""

from __future__ import annotations

import shutil
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from cli_support import Ran, run_space

from space.calibfile import read_calibration
from space.calibration.detections import Detection, write_detections
from space.calibration.extrinsics import read_survey
from space.calibration.room import pose_errors
from space.calibration.sim_sessions import (
    floor_marks,
    render_wand_session,
    true_pose,
    wand_path,
    write_survey,
)
from space.calibration.wand import observe_cameras
from space.config import load_room
from space.geometry import Pose

pytestmark = pytest.mark.slow  # the calibrated simulated room

RULER = (5, 23)  # the two wand positions whose distance is "measured with a tape"


@pytest.fixture(scope="module")
def session(room_calibration, tmp_path_factory):
    """A copy of the calibrated simulated room, a detections CSV of a 50-position session,
    the floor-mark survey and the ruler's length."""
    root = tmp_path_factory.mktemp("wand-detections")
    src = Path(room_calibration.path).parent
    shutil.copytree(src, root / "room")
    room = load_room(root / "room" / Path(room_calibration.path).name)
    marks = floor_marks(room)
    positions = wand_path(room, 50, np.random.default_rng(81))
    folder = render_wand_session(room, None, positions, marks=marks, seed=82)
    calibs = {c.id: read_calibration(c.calibration) for c in room.cameras}
    observations, _ = observe_cameras(folder, calibs)
    rows = []
    for o in observations:  # the carried positions come first, bracket = position index
        name = o.extra.get("point", "")
        if not name:
            name = {RULER[0]: "ruler_a", RULER[1]: "ruler_b"}.get(o.bracket, f"p{o.bracket}")
        rows.append(Detection(o.camera, name, o.u_px, o.v_px, o.bracket, o.timestamp_ns))
    detections = write_detections(root / "detections.csv", rows)
    survey = write_survey(root / "marks.csv", np.array(list(marks.values())), list(marks))
    ruler_m = float(np.linalg.norm(positions[RULER[0]] - positions[RULER[1]]))
    mcsc, marks_csv = _as_mcsc(root, room, rows, set(marks))
    return {"room": room, "detections": detections, "survey": survey, "ruler_m": ruler_m,
            "mcsc": mcsc, "marks_csv": marks_csv}  # fmt: skip


def _as_mcsc(root: Path, room, rows: list[Detection], marks: set[str]) -> tuple[Path, Path]:
    """The carried positions as an MCSC folder (as a tracker would export them), the floor
    marks' sightings as a detections CSV beside it."""
    folder = root / "mcsc"
    folder.mkdir()
    cameras = [c.id for c in room.cameras]
    frames = sorted({d.frame for d in rows if d.point not in marks})
    column = {f: i for i, f in enumerate(frames)}
    points = np.full((3 * len(cameras), len(frames)), np.nan)
    seen = np.zeros((len(cameras), len(frames)))
    for d in rows:
        if d.point in marks:
            continue
        c, f = cameras.index(d.camera), column[d.frame]
        points[3 * c : 3 * c + 3, f] = (d.u_px, d.v_px, 1.0)
        seen[c, f] = 1
    np.savetxt(folder / "points.dat", points, fmt="%.6f")
    np.savetxt(folder / "IdMat.dat", seen, fmt="%d")
    np.savetxt(folder / "Res.dat", [c.resolution_px for c in room.cameras], fmt="%d")
    (folder / "camera_order.txt").write_text("\n".join(cameras) + "\n")
    marks_csv = write_detections(
        root / "marks-detections.csv", [replace(d, frame=None) for d in rows if d.point in marks]
    )
    return folder, marks_csv  # fmt: skip


def _error_lines(run: Ran) -> list[str]:
    return [line for line in run.stderr.splitlines() if line.strip() and "…" not in line]


def _cli(room, *argv: str) -> Ran:
    return run_space("calibrate", "extrinsics", "--config", str(room.path), "--method",
                     "wand", *argv)  # fmt: skip


def _poses(room) -> dict[str, tuple[Pose, dict]]:
    out = {}
    for cam in room.cameras:
        calib = read_calibration(cam.calibration)
        with Path(cam.calibration).open("rb") as f:
            info = tomllib.load(f)["extrinsics"]
        out[cam.id] = (calib.extrinsics, info)
    return out


@pytest.mark.parametrize("scale", ["floor", "distance"])
def test_wand_from_detections_meets_the_targets(session, scale):
    room = session["room"]
    argv = ["--detections", str(session["detections"]), "--survey", str(session["survey"]),
            "--scale", scale]  # fmt: skip
    if scale == "distance":
        argv += ["--known-distance", "ruler_a", "ruler_b", f"{session['ruler_m']:.4f}"]
    run = _cli(room, *argv)
    assert run.returncode == 0, run.stderr
    print(f"\n--scale {scale}:")
    for cam in room.cameras:
        pose, info = _poses(room)[cam.id]
        centre_m, angle_deg = pose_errors(pose, true_pose(cam))
        print(
            f"  {cam.id}: centre {1e3 * centre_m:.2f} mm, rotation {angle_deg:.4f}° from the "
            f"truth, rms {info['rms_px']:.3f} px ({info['method']})"
        )
        assert info["method"] == f"wand ({scale} scale)"
        assert centre_m < 0.01 and angle_deg < 0.1 and info["rms_px"] < 0.2


def test_wand_from_an_mcsc_folder_and_floor_mark_detections(session):
    room = session["room"]
    run = _cli(
        room,
        "--detections",
        str(session["mcsc"]),
        "--detections",
        str(session["marks_csv"]),
        "--survey",
        str(session["survey"]),
        "--scale",
        "floor",
    )
    assert run.returncode == 0, run.stderr
    for cam in room.cameras:
        pose, info = _poses(room)[cam.id]
        centre_m, angle_deg = pose_errors(pose, true_pose(cam))
        assert centre_m < 0.01 and angle_deg < 0.1 and info["rms_px"] < 0.2, cam.id


def test_detections_need_a_scale_other_than_ranges(session):
    run = _cli(session["room"], "--detections", str(session["detections"]), "--survey",
               str(session["survey"]))  # fmt: skip
    assert run.returncode == 2
    assert "no radiometric ranges" in run.stderr and len(_error_lines(run)) == 1


def test_known_distance_end_never_seen_is_named(session):
    run = _cli(session["room"], "--detections", str(session["detections"]), "--survey",
               str(session["survey"]), "--scale", "distance", "--known-distance", "ruler_a",
               "ruler_z", "1.0")  # fmt: skip
    assert run.returncode == 2
    assert "'ruler_z'" in run.stderr and len(_error_lines(run)) == 1


def test_survey_names_are_the_marks(session):
    assert set(read_survey(session["survey"])) == set(floor_marks(session["room"]))
