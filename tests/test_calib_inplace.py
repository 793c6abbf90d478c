"""The room calibrated in place from one wand wave: radiometry, falloff and the emitter's
pattern fitted from the sightings' triangulated distances and angles, against the
simulator's truth; and waves that cannot work, each refused in one line with exit status 2.

The accuracy test fits a rendered wave with each camera's response and intrinsics from the
shared calibrated room (other sessions); the bad-input tests need only files a wave can be
measured with, so they carry the simulated lens's own response and intrinsics (what the
error says does not depend on them).
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from space.apps.cli import main as cli_main
from space.calibfile import CameraCalibration, read_calibration, write_calibration
from space.calibration.emitter import read_emitter
from space.calibration.inplace import Sightings, _check_spread, fit_sightings
from space.calibration.inplace_room import fit_observations, fit_room_in_place, observe_wave_sim
from space.calibration.observe import SpotObservation
from space.calibration.offaxis import natural_falloff
from space.calibration.room import ROOM_SETTINGS, SIM_EMITTER, pose_errors
from space.calibration.sim_sessions import (
    floor_marks,
    render_wand_session,
    true_pose,
    wave_path,
    write_survey,
)
from space.calibration.truthfiles import true_falloff
from space.calibration.wand import WandCamera, _similarity, calibrate_wand
from space.config import load_room
from space.errors import CalibrationError
from space.sim import SimCamera

EXAMPLE = Path(__file__).resolve().parents[1] / "deploy" / "room.example.toml"


def _room_copy(folder: Path):
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(EXAMPLE, folder / "room.toml")
    return load_room(folder / "room.toml")


# ------------------------------------------------------------------------------ accuracy


@pytest.fixture(scope="module")
def inplace(room_calibration, tmp_path_factory):
    """A 300-position wave (one every 0.5 s, 5 and 3 mA) fitted in place with the calibrated
    room's responses and intrinsics."""
    root = tmp_path_factory.mktemp("inplace")
    room = _room_copy(root)
    basics = {}
    for cam in room_calibration.cameras:
        c = read_calibration(cam.calibration)
        basics[cam.id] = CameraCalibration(
            camera=cam.id, response=c.response, settings=c.settings, intrinsics=c.intrinsics,
            intrinsics_info=c.intrinsics_info,
        )  # fmt: skip
    observations, t_r = observe_wave_sim(room, basics, seed=31, positions=300, stop_s=0.5)
    run = fit_observations(room, observations, basics, floor_marks(room),
                           reference_exposure_s=t_r, report_dir=root / "report")  # fmt: skip
    return room, run


@pytest.mark.slow
def test_the_wave_gives_the_emitter_falloff_and_ranges(inplace):
    room, run = inplace
    r = run.result
    print(f"m = {r.emitter.m:.4f} ± {r.sigma_m:.4f}, {run.sightings} sightings")
    assert r.emitter.m == pytest.approx(1.0, abs=0.02)  # the simulated IRED's cos θe
    truth = SimCamera("room", 5)
    for cam in room.cameras:
        c = r.cameras[cam.id]
        rms = float(np.sqrt(np.mean(c.range_residual_rel**2)))
        falloff = c.falloff.falloff
        errors = {
            a: float(falloff(math.radians(a)) / true_falloff(truth, np.radians([a]))[0] - 1)
            for a in (10, 20, 30, 40)
        }
        print(
            cam.id,
            f"ranges {100 * rms:.2f} % rms",
            {a: f"{100 * e:+.2f} %" for a, e in errors.items()},
        )
        assert rms < 0.02
        assert c.currents_ma == (3.0, 5.0)
        assert all(abs(e) < 0.015 for e in errors.values()), cam.id
        centre_m, angle_deg = pose_errors(r.geometry.poses[cam.id].pose, true_pose(cam))
        assert centre_m < 0.005 and angle_deg < 0.05


@pytest.mark.slow
def test_the_files_hold_everything_the_nodes_need(inplace):
    room, run = inplace
    for cam in room.cameras:
        calib = read_calibration(run.written[cam.id])
        assert calib.radiometric is not None and calib.falloff is not None
        assert calib.extrinsics is not None and calib.intrinsics is not None
        assert calib.settings == ROOM_SETTINGS
        assert calib.radiometric_info["method"].startswith("in place")
        assert calib.radiometric_info["currents_ma"] == [3.0, 5.0]
        assert np.all(np.linalg.eigvalsh(calib.radiometric.covariance) > 0)
    emitter = read_emitter(run.emitter_path)
    assert emitter.source == "calibrated" and emitter.pattern.m == pytest.approx(1.0, abs=0.02)
    assert all(p.stat().st_size > 0 for p in run.reports)


def _projected_wave(room, positions: int, noise_px: float) -> list[SpotObservation]:
    """A wave's pixels without slopes: the IRED projected through each camera's true pose
    and lens, with centroid noise (no rendering)."""
    rng = np.random.default_rng(12)
    stops = [("", p) for p in wave_path(room, positions, rng)]
    stops += list(floor_marks(room).items())
    lens = SimCamera("room", 5).true_intrinsics
    out = []
    for bracket, (name, p) in enumerate(stops):
        for cam in room.cameras:
            x = true_pose(cam).to_cam(p[None])[0]
            if x[2] <= 0:
                continue
            u, v = lens.project_normalised(x[None, :2] / x[2])[0]
            u, v = (u, v) + noise_px * rng.standard_normal(2)
            if 20 < u < lens.width - 20 and 20 < v < lens.height - 20:
                nan = math.nan
                out.append(SpotObservation(cam.id, bracket, bracket, 5.0, u, v, noise_px, nan,
                                           nan, (), extra={"point": name}))  # fmt: skip
    return out


def test_the_floor_marks_place_the_wave_geometry_exactly():
    """The adjustment's frame rows are soft (the survey's 1 mm against pixels known to a
    hundredth of one): the solution is then moved onto the marks by their best similarity,
    so nothing of the frame is left to the optimiser's convergence."""
    room = load_room(EXAMPLE)
    observations = _projected_wave(room, 50, noise_px=0.01)
    lens = SimCamera("room", 5).true_intrinsics
    cameras = {c.id: WandCamera(lens, None) for c in room.cameras}
    marks = floor_marks(room)
    result = calibrate_wand(observations, cameras, marks, emitter=SIM_EMITTER, scale="floor")
    index = {int(b): i for i, b in enumerate(result.brackets)}
    named = {o.bracket: o.extra["point"] for o in observations if o.extra["point"]}
    solved = np.array([result.points_m[index[b]] for b in named])
    surveyed = np.array([marks[n] for n in named.values()])
    s, R, t = _similarity(solved, surveyed, True)
    assert s == pytest.approx(1.0, abs=1e-9)
    assert np.allclose(R, np.eye(3), atol=1e-9) and np.allclose(t, 0.0, atol=1e-9)
    assert result.floor_rms_m < 5e-4
    for cam in room.cameras:
        centre_m, angle_deg = pose_errors(result.poses[cam.id].pose, true_pose(cam))
        assert centre_m < 2e-3 and angle_deg < 0.02, cam.id


# ------------------------------------------------------------------------------ bad input


@pytest.fixture(scope="module")
def lens_room(tmp_path_factory):
    """The example room with files holding the simulated lens's own response and intrinsics
    and the room's measurement settings: enough to measure a wave."""
    root = tmp_path_factory.mktemp("inplace-bad")
    room = _room_copy(root)
    truth = SimCamera("room", 5)
    for cam in room.cameras:
        write_calibration(cam.calibration, CameraCalibration(
            camera=cam.id, response=truth.true_inverse_response(), settings=ROOM_SETTINGS,
            intrinsics=truth.true_intrinsics,
        ))  # fmt: skip
    return room


def _wave(room, folder: Path, positions: int, **kwargs) -> Path:
    """A short wave written as a frame folder with its survey (full frames: keep it short)."""
    rng = np.random.default_rng(5)
    marks = floor_marks(room)
    path = wave_path(room, positions, rng)
    render_wand_session(room, folder, path, marks=marks, seed=41, **kwargs)
    write_survey(folder / "survey.csv", np.array(list(marks.values())), list(marks))
    return folder


def _run(room, frames: Path, capsys) -> tuple[int, str]:
    code = cli_main(["calibrate", "room", "--in-place", "--config", str(room.path),
                     "--frames", str(frames)])  # fmt: skip
    return code, capsys.readouterr().err


def test_a_wave_no_two_cameras_saw_at_once_is_refused(lens_room, tmp_path, capsys):
    frames = _wave(lens_room, tmp_path / "wave", 4, camera_ids=["cam0"])
    code, err = _run(lens_room, frames, capsys)
    assert code == 2
    line = err.strip().splitlines()[-1]
    assert "two cameras at once" in line and "views overlap" in line


def test_a_wave_at_one_current_says_k1_and_k3_cannot_be_separated(lens_room):
    """(In memory: the command's way to this line is the test above's.)"""
    marks = floor_marks(lens_room)
    path = wave_path(lens_room, 12, np.random.default_rng(6))
    folder = render_wand_session(lens_room, None, path, marks=marks, seed=42)  # 5 mA throughout
    calibs = {c.id: read_calibration(c.calibration) for c in lens_room.cameras}
    with pytest.raises(CalibrationError) as info:
        fit_room_in_place(lens_room, folder, calibs, marks)
    line = str(info.value)
    assert "one drive current (5 mA)" in line and "k1 and k3" in line and "\n" not in line
    assert "switch the IRED between two or three currents" in line


def _sightings(distance_m, theta_c_deg, theta_e_deg, current_ma=(3.0, 5.0), n=60):
    """Sightings of one camera spread over the given ranges (each a (low, high) pair)."""
    t = np.linspace(0.0, 1.0, n)

    def spread(lo_hi):
        return lo_hi[0] + (lo_hi[1] - lo_hi[0]) * t

    return Sightings(
        cameras=("cam0",), camera=np.zeros(n, dtype=int), slope=np.ones(n),
        sigma_slope=np.full(n, 0.01), current_ma=np.resize(np.asarray(current_ma), n),
        distance_m=spread(distance_m), theta_c_rad=np.radians(spread(theta_c_deg)),
        theta_e_rad=np.radians(spread(theta_e_deg)), bracket=np.arange(n),
    )  # fmt: skip


def test_a_good_spread_passes():
    _check_spread(_sightings((1.5, 6.0), (1.0, 45.0), (25.0, 75.0)))


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (((3.1, 3.4), (1.0, 45.0), (25.0, 75.0)), "between 3.10 and 3.40 m; carry it nearer"),
        (((1.5, 6.0), (1.0, 20.0), (25.0, 75.0)), "θc 1°–20° only; its falloff needs"),
        (((1.5, 6.0), (1.0, 45.0), (50.0, 60.0)), r"θe 50°–60° only; P\(θe\) needs a spread"),
    ],
)
def test_too_narrow_a_spread_names_what_is_missing(args, words):
    with pytest.raises(CalibrationError, match=words) as info:
        _check_spread(_sightings(*args))
    assert "\n" not in str(info.value)


def test_a_camera_at_one_current_only_is_named():
    with pytest.raises(CalibrationError, match="camera cam0 saw the IRED at one drive current"):
        _check_spread(_sightings((1.5, 6.0), (1.0, 45.0), (25.0, 75.0), current_ma=(5.0,)))


def test_the_bench_splits_the_files_error_into_frame_and_shape(tmp_path):
    """The in-place bench's noise-free figure: true files have none; every camera moved by
    the same 1 mm is a misplaced frame (all of it explained by a rigid transform); one camera
    moved alone is the cameras' shape."""
    from space.apps.bench.calibration_inplace import geometry_errors

    lens = SimCamera("room", 5).true_intrinsics

    def room_with(name: str, shift_m) -> object:
        room = _room_copy(tmp_path / name)
        for cam, shift in zip(room.cameras, shift_m, strict=True):
            pose = true_pose(cam)
            moved = type(pose)(pose.R_world_from_cam, pose.t_world_from_cam + np.asarray(shift))
            write_calibration(cam.calibration, CameraCalibration(
                camera=cam.id, intrinsics=lens, extrinsics=moved,
            ))  # fmt: skip
        return room

    mm = 1e-3
    got = geometry_errors({
        "true": room_with("true", [(0, 0, 0)] * 4),
        "frame": room_with("frame", [(mm, 0, 0)] * 4),
        "shape": room_with("shape", [(mm, 0, 0)] + [(0, 0, 0)] * 3),
    }, samples=20)  # fmt: skip
    assert got["true"]["rms_mm"] < 1e-6
    assert got["frame"]["rms_mm"] == pytest.approx(1.0, rel=1e-3)
    assert got["frame"]["after_rigid_mm"] < 1e-6 and got["frame"]["centre_max_mm"] == (
        pytest.approx(1.0)
    )
    assert 0.01 < got["shape"]["after_similarity_mm"] <= got["shape"]["rms_mm"] < 1.0


def _corner_session(rng: np.random.Generator) -> Sightings:
    """One camera's sightings of a lens whose stop starts to clip at 44.7°: most within 44.5°
    at θe 25–78°, and 80 past 45° at θe 81–86° (dim: the upper walls beside the camera)."""
    n, corner = 600, 80
    theta_c = np.radians(np.r_[rng.uniform(0.0, 44.5, n), rng.uniform(45.0, 48.0, corner)])
    theta_e = np.radians(np.r_[rng.uniform(25.0, 78.0, n), rng.uniform(81.0, 86.0, corner)])
    d = np.r_[rng.uniform(1.5, 6.0, n), rng.uniform(4.0, 5.0, corner)]
    current = np.where(rng.random(n + corner) < 0.5, 3.0, 5.0)
    k1, k3, k5, k6 = 100.0, -20.0, 0.05, 0.1
    v = natural_falloff(np.array([0.25, 5.714, 4.762]), theta_c)  # the room lens's shape
    slope = v * np.cos(theta_e) * (k1 * current + k3) / d**2 + k5 * current + k6
    sigma = 0.003 * slope + 0.06
    return Sightings(
        cameras=("cam0",), camera=np.zeros(slope.size, int),
        slope=slope + sigma * rng.standard_normal(slope.size), sigma_slope=sigma,
        current_ma=current, distance_m=d, theta_c_rad=theta_c, theta_e_rad=theta_e,
        bracket=np.arange(slope.size),
    )  # fmt: skip


def test_the_falloff_takes_the_dim_corner_sightings_the_ks_and_m_leave_out():
    every = _corner_session(np.random.default_rng(20))
    intrinsics = {"cam0": SimCamera("room").true_intrinsics}
    cameras, m, _, used, _ = fit_sightings(every, intrinsics, 1.2, 0.0)
    assert m == pytest.approx(1.0, abs=0.01)
    assert np.degrees(used.theta_e_rad.max()) <= 80.0  # the k's and m: θe ≤ 80°
    fit = cameras["cam0"].falloff
    assert fit.model == "natural" and np.degrees(fit.theta_rad.max()) > 47.0
    truth = np.array([0.25, 5.714, 4.762])
    for angle_deg in (30.0, 40.0, 45.0, 46.0):
        theta = math.radians(angle_deg)
        error = float(fit.falloff(theta)) / float(natural_falloff(truth, np.array(theta))) - 1
        assert abs(error) < 0.01, (angle_deg, error)
