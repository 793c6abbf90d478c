"""``space calibrate extrinsics --tags / --detections`` on real, public data.

- ``tests/data/opencv-gridboard``: OpenCV's ArUco GridBoard photograph (35 tags of the
  tutorial's own dictionary, 640x480) with the tutorial's camera parameters. Pose with known
  intrinsics, against OpenCV's board-pose sample (every tag corner, ``solvePnP``).
- ``tests/data/braid-april-cal``: AprilTag detections of three Basler cameras (1920x1080) of a
  non-planar tag object, and of one camera with its intrinsics, from Braid's
  ``braid-april-cal`` tests. No intrinsics: DLT, then refined; the reference is the bound
  their test asserts (mean reprojection distance < 5 px) and the plain DLT.

See each folder's README for source and licence.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest
from cli_support import Ran, run_space

from space.calibfile import CameraCalibration, write_calibration
from space.calibration.detections import read_braid_apriltags
from space.calibration.extrinsics import commented_out, read_survey
from space.calibration.tags import dlt
from space.geometry import Intrinsics

DATA = Path(__file__).resolve().parent / "data"
GRID = DATA / "opencv-gridboard"
BRAID = DATA / "braid-april-cal"
BRAID_CAMS = ("Basler-40022055", "Basler-40025042", "Basler-40025383")
TUTORIAL_K = Intrinsics(fx=628.158, fy=628.156, cx=324.099, cy=260.908,
                        distortion=np.array([0.0995485, -0.206384, 0.00754589, 0.00336531, 0.0]),
                        width=640, height=480)  # fmt: skip


def _room(tmp: Path, cameras: dict[str, tuple[int, int]]) -> Path:
    blocks = [
        f'[[cameras]]\nid = "{c}"\ncalibration = "{c}.toml"\nresolution_px = [{w}, {h}]\n'
        f'[cameras.source]\nkind = "folder"\npath = "frames"\n'
        for c, (w, h) in cameras.items()
    ]
    text = ('[room]\nid = "lab"\nsize_m = [5.0, 5.0, 3.0]\n[zenoh]\nmode = "client"\n'
            'connect = ["tcp/127.0.0.1:7447"]\n\n' + "\n".join(blocks))  # fmt: skip
    path = tmp / "room.toml"
    path.write_text(text)
    return path


def _cli(*argv: str) -> Ran:
    return run_space("calibrate", "extrinsics", *argv)


def _one_line_error(run: Ran, *words: str) -> str:
    assert run.returncode == 2, run.stdout + run.stderr
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in run.stderr, run.stderr
    for word in words:
        assert word in lines[0], lines[0]
    return lines[0]


def _toml(path: Path) -> dict:
    with path.open("rb") as f:
        return tomllib.load(f)


# ------------------------------------------------------------------------- the GridBoard photo


@pytest.fixture(scope="module")
def opencv_board_pose() -> dict:
    """OpenCV's board-pose sample: detect the markers, match every corner to the board, and
    solvePnP with the tutorial's camera parameters."""
    storage = cv2.FileStorage(str(GRID / "tutorial_dict.yml"), cv2.FILE_STORAGE_READ)
    dictionary = cv2.aruco.Dictionary()
    assert dictionary.readDictionary(storage.root())
    board = cv2.aruco.GridBoard((5, 7), 0.04, 0.01, dictionary)
    image = cv2.imread(str(GRID / "gboriginal.png"), cv2.IMREAD_GRAYSCALE)
    corners, ids, _ = cv2.aruco.ArucoDetector(dictionary).detectMarkers(image)
    obj, img = board.matchImagePoints(corners, ids)
    k = TUTORIAL_K
    ok, rvec, tvec = cv2.solvePnP(obj, img, k.K, k.distortion)
    assert ok
    projected, _ = cv2.projectPoints(obj, rvec, tvec, k.K, k.distortion)
    residuals = projected.reshape(-1, 2) - img.reshape(-1, 2)
    R = cv2.Rodrigues(rvec)[0]
    centres = {str(int(i)): np.mean(p, axis=0) for i, p in zip(board.getIds(), board.getObjPoints(),
                                                                strict=True)}  # fmt: skip
    return {
        "centre_m": (-R.T @ tvec).reshape(3),
        "rms_px": float(np.sqrt(np.mean(np.sum(residuals**2, axis=1)))),
        "tags": len(ids),
        "tag_centres_m": centres,
    }


def test_gridboard_survey_is_the_boards_geometry(opencv_board_pose):
    survey = read_survey(GRID / "survey.csv")
    assert sorted(survey) == sorted(opencv_board_pose["tag_centres_m"])
    for tag, xyz in survey.items():
        assert xyz == pytest.approx(opencv_board_pose["tag_centres_m"][tag], abs=1e-6)


def test_gridboard_pose_with_known_intrinsics(tmp_path, opencv_board_pose):
    room = _room(tmp_path, {"cam0": (640, 480)})
    write_calibration(tmp_path / "cam0.toml", CameraCalibration(camera="cam0",
                                                                intrinsics=TUTORIAL_K))  # fmt: skip
    run = _cli("--config", str(room), "--tags", str(GRID / "survey.csv"), "--images",
               f"cam0={GRID / 'gboriginal.png'}", "--dictionary", str(GRID / "tutorial_dict.yml"),
               "--report", str(tmp_path / "report"))  # fmt: skip
    assert run.returncode == 0, run.stderr
    ext = _toml(tmp_path / "cam0.toml")["extrinsics"]
    centre = np.array(ext["t_world_from_cam"])
    offset_mm = 1e3 * np.linalg.norm(centre - opencv_board_pose["centre_m"])
    print(f"\ngrid board: ours rms {ext['rms_px']:.3f} px over {ext['points']} tag centres, "
          f"OpenCV sample {opencv_board_pose['rms_px']:.3f} px over {4 * opencv_board_pose['tags']}"
          f" corners; camera centres {offset_mm:.2f} mm apart at "
          f"{1e3 * np.linalg.norm(centre):.0f} mm")  # fmt: skip
    assert ext["points"] == opencv_board_pose["tags"] == 35
    assert ext["method"] == "tags (pose)"
    assert ext["rms_px"] <= opencv_board_pose["rms_px"]
    assert offset_mm < 3.0
    assert (tmp_path / "report" / "extrinsics_residuals.png").stat().st_size > 0
    assert (tmp_path / "report" / "extrinsics_cam0.png").stat().st_size > 0


def test_planar_board_without_intrinsics_is_refused(tmp_path):
    room = _room(tmp_path, {"cam0": (640, 480)})
    run = _cli(
        "--config",
        str(room),
        "--tags",
        str(GRID / "survey.csv"),
        "--images",
        f"cam0={GRID / 'gboriginal.png'}",
        "--dictionary",
        str(GRID / "tutorial_dict.yml"),
    )
    _one_line_error(run, "camera cam0", "no intrinsics", "one plane", "calibrate intrinsics")
    assert not (tmp_path / "cam0.toml").exists()


def test_tag_not_in_the_survey_names_it(tmp_path):
    lines = (GRID / "survey.csv").read_text().splitlines()
    survey = tmp_path / "survey.csv"
    survey.write_text("\n".join(line for line in lines if not line.startswith("17,")) + "\n")
    room = _room(tmp_path, {"cam0": (640, 480)})
    write_calibration(tmp_path / "cam0.toml", CameraCalibration(camera="cam0",
                                                                intrinsics=TUTORIAL_K))  # fmt: skip
    run = _cli(
        "--config",
        str(room),
        "--tags",
        str(survey),
        "--images",
        f"cam0={GRID / 'gboriginal.png'}",
        "--dictionary",
        str(GRID / "tutorial_dict.yml"),
    )
    _one_line_error(run, "gboriginal.png", "'17'", "survey lacks")


def test_image_without_tags_is_listed(tmp_path):
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((480, 640), 128, np.uint8))
    room = _room(tmp_path, {"cam0": (640, 480)})
    write_calibration(tmp_path / "cam0.toml", CameraCalibration(camera="cam0",
                                                                intrinsics=TUTORIAL_K))  # fmt: skip
    run = _cli("--config", str(room), "--tags", str(GRID / "survey.csv"),
               "--images", f"cam0={GRID / 'gboriginal.png'}", "--images", f"cam0={blank}",
               "--dictionary", str(GRID / "tutorial_dict.yml"))  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert "left out: camera cam0 view blank.png: no" in run.stdout


# ------------------------------------------------------------ braid-april-cal's AprilTag data


def _plain_dlt_rms_px(path: Path, survey: dict) -> tuple[str, float]:
    """braid-april-cal's own way without intrinsics: a DLT; its reprojection RMS (px)."""
    camera, _, found = read_braid_apriltags(path)
    seen: dict[str, list] = {}
    for d in found:
        seen.setdefault(d.point, []).append((d.u_px, d.v_px))
    obj = np.array([survey[p] for p in seen])
    img = np.array([np.mean(v, axis=0) for v in seen.values()])
    P = dlt(obj, img)
    h = np.column_stack([obj, np.ones(len(obj))]) @ P.T
    return camera, float(np.sqrt(np.mean(np.sum((h[:, :2] / h[:, 2:] - img) ** 2, axis=1))))


def test_nonplanar_object_without_intrinsics(tmp_path):
    files = sorted(BRAID.glob("2*_apriltags*.csv"))
    assert len(files) == 3
    room = _room(tmp_path, dict.fromkeys(BRAID_CAMS, (1920, 1080)))
    argv = ["--config", str(room), "--survey", str(BRAID / "survey.csv")]
    for f in files:
        argv += ["--detections", str(f)]
    run = _cli(*argv, "--report", str(tmp_path / "report"))
    assert run.returncode == 0, run.stderr
    survey = read_survey(BRAID / "survey.csv")
    print()
    for f in files:
        camera, plain = _plain_dlt_rms_px(f, survey)
        calib = _toml(tmp_path / f"{camera}.toml")
        ext, k = calib["extrinsics"], calib["intrinsics"]
        print(
            f"{camera}: ours rms {ext['rms_px']:.2f} px over {ext['points']} tags "
            f"(fx {k['fx']:.0f}, fy {k['fy']:.0f}, cx {k['cx']:.0f}, cy {k['cy']:.0f}); "
            f"plain DLT rms {plain:.2f} px; braid-april-cal's bound: mean < 5 px"
        )
        assert ext["method"] == "tags (DLT, then intrinsics refined)"
        assert ext["rms_px"] < 5.0
        assert ext["rms_px"] < plain  # distortion refined: below the plain DLT
        # Same lenses and sensors: a plausible, consistent camera.
        assert 0.3 * 1920 < k["cx"] < 0.7 * 1920 and 0.3 * 1080 < k["cy"] < 0.7 * 1080
        assert 1500 < k["fx"] < 1900 and abs(k["fx"] / k["fy"] - 1) < 0.03
    assert (tmp_path / "report" / "extrinsics_residuals.png").stat().st_size > 0


def _single_cam_intrinsics() -> Intrinsics:
    """The camera matrix and distortion of the ROS camera-info YAML beside the detections."""
    text = (BRAID / "single-cam" / "Basler_22149788.20230613_155639.yaml").read_text()
    values = [float(line.strip()[2:]) for line in text.splitlines() if line.strip()[:2] == "- "]
    K, dist = np.array(values[:9]).reshape(3, 3), np.array(values[9:14])
    return Intrinsics(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], distortion=dist,
                      width=1280, height=1024)  # fmt: skip


def test_single_camera_with_its_intrinsics(tmp_path):
    camera = "Basler-22149788"
    room = _room(tmp_path, {camera: (1280, 1024)})
    write_calibration(
        tmp_path / f"{camera}.toml",
        CameraCalibration(camera=camera, intrinsics=_single_cam_intrinsics()),
    )
    run = _cli("--config", str(room), "--survey", str(BRAID / "single-cam" / "survey.csv"),
               "--detections", str(BRAID / "single-cam" / "all.csv"))  # fmt: skip
    assert run.returncode == 0, run.stderr
    ext = _toml(tmp_path / f"{camera}.toml")["extrinsics"]
    print(
        f"\n{camera}: rms {ext['rms_px']:.2f} px over {ext['points']} tags with its own "
        "intrinsics; braid-april-cal's bound: mean < 10 px"
    )
    _, _, found = read_braid_apriltags(BRAID / "single-cam" / "all.csv")
    raised = commented_out(BRAID / "single-cam" / "survey.csv") & {d.point for d in found}
    assert raised and f"left out: {sorted(raised, key=str)[0]}: commented out" in run.stdout
    assert ext["points"] == len({d.point for d in found} - raised) and ext["rms_px"] < 10.0


def test_single_camera_survey_without_a_seen_tag_names_it(tmp_path):
    camera = "Basler-22149788"
    survey = tmp_path / "survey.csv"
    survey.write_text(
        "\n".join(
            line
            for line in (BRAID / "single-cam" / "survey.csv").read_text().splitlines()
            if not line.startswith("#2,")
        )
        + "\n"
    )
    room = _room(tmp_path, {camera: (1280, 1024)})
    run = _cli("--config", str(room), "--survey", str(survey), "--detections",
               str(BRAID / "single-cam" / "all.csv"))  # fmt: skip
    _one_line_error(run, "all.csv data row", "'2'", "survey lacks")


def test_detections_of_a_camera_the_room_lacks(tmp_path):
    room = _room(tmp_path, {"Basler-40022055": (1920, 1080)})
    run = _cli("--config", str(room), "--survey", str(BRAID / "survey.csv"),
               "--detections", str(BRAID / "25042_apriltags20210824_164949.csv"))  # fmt: skip
    _one_line_error(run, "25042_apriltags", "Basler-40025042", "not in the room")


def test_too_few_points_and_points_on_a_line(tmp_path):
    room = _room(tmp_path, {"cam0": (640, 480)})
    write_calibration(tmp_path / "cam0.toml", CameraCalibration(camera="cam0",
                                                                intrinsics=TUTORIAL_K))  # fmt: skip
    survey = tmp_path / "survey.csv"
    survey.write_text("tag,x_m,y_m,z_m\n" + "".join(f"{i},{0.1 * i},0,0\n" for i in range(8)))
    few = tmp_path / "few.csv"
    few.write_text("camera,point,u_px,v_px\n" + "".join(f"cam0,{i},{100 + 20 * i},{200 + i}\n"
                                                          for i in range(4)))  # fmt: skip
    run = _cli("--config", str(room), "--survey", str(survey), "--detections", str(few))
    _one_line_error(run, "camera cam0", "4 point(s) seen", "at least 6")
    line = tmp_path / "line.csv"
    line.write_text("camera,point,u_px,v_px\n" + "".join(f"cam0,{i},{100 + 20 * i},{200 + i}\n"
                                                           for i in range(8)))  # fmt: skip
    run = _cli("--config", str(room), "--survey", str(survey), "--detections", str(line))
    _one_line_error(run, "camera cam0", "one line")
