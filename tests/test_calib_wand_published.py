"""The wand-free method on real detections against a published calibration: flydra's
``sample_calibration`` (``tests/data/flydra-sample-calibration``), a MultiCamSelfCal result of
five 656 × 491 cameras in millimetres: each camera's 3 × 4 projection (``camera*.Pmat.cal``),
its centre (``Cst.dat``) and the bright point's detections it was fitted to, each beside the
point's reconstructed position (``cam*.points4cal.dat``: x, y, z, 1, u, v, 1).

What a lab would do with the product: give each camera's intrinsics from a prior calibration
(here the published projection's own, split by RQ, no distortion), name four reconstructed
positions as surveyed marks that fix the room frame and one distance between two others (a
tape measure's), and let
``space calibrate extrinsics --method wand --scale distance`` find the poses from the
detections alone. The camera centres are then compared with the published ones (mm), and the
distances between cameras, lengths that neither the marks nor the known distance give, and
each camera's reprojection error with the published projection's on the same detections.
The method refines the intrinsics (prior σ 5 px) and a 5-coefficient distortion with the poses
(the published projections have none), so the two fits differ in more than the poses.
"""

from __future__ import annotations

import itertools
import tomllib
from pathlib import Path

import numpy as np
import pytest
from cli_support import run_space

from space.calibfile import CameraCalibration, write_calibration
from space.calibration.detections import Detection, write_detections
from space.geometry import Intrinsics

DATA = Path(__file__).resolve().parent / "data" / "flydra-sample-calibration"
CAMERAS = [line.strip() for line in (DATA / "camera_order.txt").read_text().split() if line]
SIZE = (656, 491)
MM = 1e-3

pytestmark = pytest.mark.slow  # a 506-position bundle adjustment of five cameras, ~1.5 min


def _published() -> tuple[dict, dict]:
    """Per camera its (3, 4) projection (mm) and the rows (x, y, z mm, u, v px) it was fitted to."""
    P = {c: np.loadtxt(DATA / f"camera{i + 1}.Pmat.cal") for i, c in enumerate(CAMERAS)}
    rows = {}
    for i, c in enumerate(CAMERAS):
        table = np.loadtxt(DATA / f"cam{i + 1}.points4cal.dat")
        rows[c] = np.column_stack([table[:, :3], table[:, 4:6]])
    return P, rows


def _published_rms_px(P: np.ndarray, rows: np.ndarray) -> float:
    projected = (P @ np.column_stack([rows[:, :3], np.ones(len(rows))]).T).T
    error = projected[:, :2] / projected[:, 2:] - rows[:, 3:5]
    return float(np.sqrt(np.mean(np.sum(error**2, axis=1))))


def _intrinsics(P: np.ndarray) -> Intrinsics:
    """The calibration matrix of a projection, by RQ decomposition (positive diagonal)."""
    M = P[:, :3]
    _, r = np.linalg.qr(np.flipud(M).T)
    K = np.flipud(np.fliplr(r.T))
    K = K @ np.diag(np.sign(np.diag(K)))
    K = K / K[2, 2]
    return Intrinsics(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], distortion=np.zeros(5),
                      width=SIZE[0], height=SIZE[1])  # fmt: skip


def _room(tmp: Path, P: dict) -> Path:
    blocks = []
    for c in CAMERAS:
        calibration = CameraCalibration(camera=c, intrinsics=_intrinsics(P[c]))
        write_calibration(tmp / f"{c}.toml", calibration)
        blocks.append(f'[[cameras]]\nid = "{c}"\ncalibration = "{c}.toml"\n'
                      f"resolution_px = [{SIZE[0]}, {SIZE[1]}]\n"
                      '[cameras.source]\nkind = "folder"\npath = "frames"\n')  # fmt: skip
    text = ('[room]\nid = "arena"\nsize_m = [3.0, 3.0, 2.0]\n[zenoh]\nmode = "client"\n'
            'connect = ["tcp/127.0.0.1:7447"]\n\n' + "\n".join(blocks))  # fmt: skip
    (tmp / "room.toml").write_text(text)
    return tmp / "room.toml"


def _spread(xyz: np.ndarray, n: int, start: int) -> list[int]:
    """``n`` indices of ``xyz`` far from each other (greedy farthest points from ``start``)."""
    chosen = [start]
    while len(chosen) < n:
        d = np.min(np.linalg.norm(xyz[:, None] - xyz[chosen][None], axis=2), axis=1)
        chosen.append(int(np.argmax(d)))
    return chosen


def test_wand_free_poses_against_the_published_calibration(tmp_path):
    P, rows = _published()
    positions: dict[tuple, int] = {}
    seen: dict[int, list[tuple[str, float, float]]] = {}
    for c in CAMERAS:
        for x, y, z, u, v in rows[c]:
            key = (round(x, 3), round(y, 3), round(z, 3))
            frame = positions.setdefault(key, len(positions))
            seen.setdefault(frame, []).append((c, u, v))
    xyz_mm = np.array(list(positions))
    by_all = [f for f, s in seen.items() if len(s) == len(CAMERAS)]
    picks = _spread(xyz_mm[by_all], 6, 0)
    marks = [by_all[i] for i in picks[:4]]
    ruler = [by_all[i] for i in picks[4:]]
    names = {f: f"mark_{i}" for i, f in enumerate(marks)} | {ruler[0]: "tape_a", ruler[1]: "tape_b"}
    detections = [Detection(c, names.get(f, f"p{f}"), float(u), float(v), f, None)
                  for f, s in seen.items() for c, u, v in s]  # fmt: skip
    write_detections(tmp_path / "detections.csv", detections)
    survey = "point,x_m,y_m,z_m\n" + "".join(
        f"mark_{i},{x * MM:.6f},{y * MM:.6f},{z * MM:.6f}\n"
        for i, (x, y, z) in enumerate(xyz_mm[marks])
    )
    (tmp_path / "marks.csv").write_text(survey)
    tape_m = float(np.linalg.norm(xyz_mm[ruler[0]] - xyz_mm[ruler[1]])) * MM
    room = _room(tmp_path, P)
    run = run_space("calibrate", "extrinsics", "--config", str(room), "--method", "wand",
                    "--detections", str(tmp_path / "detections.csv"), "--survey",
                    str(tmp_path / "marks.csv"), "--scale", "distance", "--known-distance",
                    "tape_a", "tape_b", f"{tape_m:.6f}")  # fmt: skip
    assert run.returncode == 0, run.stderr
    published = dict(zip(CAMERAS, np.loadtxt(DATA / "Cst.dat"), strict=True))
    ours, rms = {}, {}
    for c in CAMERAS:
        with (tmp_path / f"{c}.toml").open("rb") as f:
            ext = tomllib.load(f)["extrinsics"]
        ours[c] = np.array(ext["t_world_from_cam"]) / MM
        rms[c] = ext["rms_px"]
    print(f"\nflydra sample calibration, {len(positions)} positions, tape {tape_m:.4f} m:")
    offsets = {}
    for c in CAMERAS:
        offsets[c] = float(np.linalg.norm(ours[c] - published[c]))
        theirs = _published_rms_px(P[c], rows[c])
        print(f"  {c}: centre {offsets[c]:.1f} mm from the published; rms ours {rms[c]:.2f} px, "
              f"published projection {theirs:.2f} px")  # fmt: skip
        assert rms[c] < theirs, c
    ratios = []
    for a, b in itertools.combinations(CAMERAS, 2):
        d_ours = np.linalg.norm(ours[a] - ours[b])
        d_pub = np.linalg.norm(published[a] - published[b])
        ratios.append(d_ours / d_pub - 1)
        print(f"  {a}-{b}: {d_ours:.1f} mm, published {d_pub:.1f} mm "
              f"({100 * ratios[-1]:+.2f} %)")  # fmt: skip
    assert max(offsets.values()) < 100.0
    assert max(abs(r) for r in ratios) < 0.1
