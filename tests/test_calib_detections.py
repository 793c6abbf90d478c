"""Detections made by other tools: the product's CSV, MCSC folders, braid-april-cal CSVs.

``tests/data/flydra-mcsc``: a real MultiCamSelfCal input folder of flydra's (11 cameras of a
fly arena, one LED waved through it; every 5th frame kept, as its own configuration's
``Use-Nth-Frame: 5``). It carries no published calibration, so the import is checked by what
a wrong import would break: each camera pair's pixels of one frame must obey one epipolar
geometry (OpenCV's RANSAC fundamental matrix), which pixels paired across different frames do
not.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from space.calibration.detections import (
    Detection,
    by_camera,
    read_braid_apriltags,
    read_detections,
    read_mcsc,
    write_detections,
)
from space.errors import CalibrationError

DATA = Path(__file__).resolve().parent / "data"
MCSC = DATA / "flydra-mcsc"


def _seen_pairs(folder, a: str, b: str):
    cams = by_camera(folder.detections)
    pa = {d.frame: (d.u_px, d.v_px) for d in cams[a]}
    pb = {d.frame: (d.u_px, d.v_px) for d in cams[b]}
    common = sorted(set(pa) & set(pb))
    return np.array([pa[f] for f in common]), np.array([pb[f] for f in common])


def test_mcsc_folder_imports_with_its_camera_order():
    folder = read_mcsc(MCSC)
    seen = np.loadtxt(MCSC / "IdMat.dat")
    assert folder.cameras[0] == "mama01_0" and len(folder.cameras) == seen.shape[0] == 11
    assert len(folder.detections) == int(seen.sum())
    assert folder.resolution_px["mama01_0"] == (656, 491)
    assert folder.resolution_px["mama08_1"] == (752, 240)
    for camera, found in by_camera(folder.detections).items():
        w, h = folder.resolution_px[camera]
        uv = np.array([(d.u_px, d.v_px) for d in found])
        assert np.all((uv >= -1) & (uv <= [w + 1, h + 1])), camera


def test_mcsc_pixels_of_one_frame_obey_one_epipolar_geometry():
    folder = read_mcsc(MCSC)
    shares = []
    for b in ("mama02_0", "mama04_0", "mama06_0", "mama08_1"):
        pa, pb = _seen_pairs(folder, "mama01_0", b)
        _, mask = cv2.findFundamentalMat(pa, pb, cv2.FM_RANSAC, 3.0, 0.999)
        _, shuffled = cv2.findFundamentalMat(pa, np.roll(pb, 11, axis=0), cv2.FM_RANSAC, 3.0,
                                             0.999)  # fmt: skip
        shares.append((b, len(pa), float(mask.mean()), float(shuffled.mean())))
    print("\nmama01_0 with: " + ", ".join(f"{b} {n} shared frames, {100 * s:.0f} % inliers at "
                                          f"3 px (frames shuffled: {100 * x:.0f} %)"
                                          for b, n, s, x in shares))  # fmt: skip
    for _, n, share, shuffled in shares:
        assert n > 200 and share > 0.6 and shuffled < 0.35


def test_mcsc_bad_folders(tmp_path):
    bad = tmp_path / "mcsc"
    shutil.copytree(MCSC, bad)
    (bad / "camera_order.txt").write_text("a\nb\n")
    with pytest.raises(CalibrationError, match=r"2 camera name.s. for the 11 rows of IdMat.dat"):
        read_mcsc(bad)
    assert read_mcsc(bad, cameras=[f"c{i}" for i in range(11)]).cameras[3] == "c3"
    (bad / "camera_order.txt").unlink()
    with pytest.raises(CalibrationError, match=r"no camera_order.txt"):
        read_mcsc(bad)
    (bad / "Res.dat").unlink()
    with pytest.raises(CalibrationError, match=r"has no Res.dat"):
        read_mcsc(bad)
    shutil.copy(MCSC / "Res.dat", bad / "Res.dat")
    (bad / "IdMat.dat").write_text("1 0 1\n")
    with pytest.raises(CalibrationError, match=r"points.dat is 33x"):
        read_mcsc(bad, cameras=["x"])


def test_detections_csv_round_trip_and_errors(tmp_path):
    rows = [Detection("cam0", "p1", 10.5, 20.25, 3, 1000), Detection("cam1", "p1", 1.0, 2.0)]
    path = write_detections(tmp_path / "d.csv", rows)
    back = read_detections(path)
    assert [(d.camera, d.point, d.u_px, d.v_px, d.frame, d.timestamp_ns) for d in back] == [
        ("cam0", "p1", 10.5, 20.25, 3, 1000), ("cam1", "p1", 1.0, 2.0, None, None)]  # fmt: skip
    assert back[1].where.endswith("d.csv line 3")
    bad = tmp_path / "bad.csv"
    bad.write_text("camera,point,u_px\ncam0,p,1\n")
    with pytest.raises(CalibrationError, match=r"lack column.s. v_px"):
        read_detections(bad)
    bad.write_text("camera,point,u_px,v_px\ncam0,p,1,2\ncam0,q,x,2\n")
    with pytest.raises(CalibrationError, match=r"bad.csv line 3: u_px 'x' is not a number"):
        read_detections(bad)
    bad.write_text("camera,point,u_px,v_px,frame\n,p,1,2,\n")
    with pytest.raises(CalibrationError, match="line 2: empty camera"):
        read_detections(bad)


def test_braid_apriltag_csv():
    camera, size, found = read_braid_apriltags(DATA / "braid-april-cal" /
                                               "25042_apriltags20210824_164949.csv")  # fmt: skip
    assert camera == "Basler-40025042" and size == (1920, 1080)
    first = found[0]
    assert (first.point, first.frame) == ("105", 1006588)
    assert (first.u_px, first.v_px) == pytest.approx((1044.1761433720444, 463.55341172829014))
