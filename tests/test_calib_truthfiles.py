"""Truth calibration files (made from the simulator's truth, for benches) and the bench that
runs the same rendered frames through calibrated and truth files."""

import dataclasses
import math

import numpy as np
import pytest

from space.apps.bench.calibration import RATIO_KEYS, parked, ratios, render_two_ways, run_fused
from space.calibfile import read_calibration
from space.calibration.offaxis import image_max_theta_rad
from space.calibration.truthfiles import true_falloff, truth_room
from space.config import dump_room, load_room
from space.sim import SimCamera

START_NS = 2_000 * 10**9


@pytest.fixture(scope="module")
def rooms(room_calibration, tmp_path_factory):
    """Two cameras of the calibrated example room, and the same two with truth files."""
    root = tmp_path_factory.mktemp("calcompare")
    (root / "calibrated").mkdir()
    two = dataclasses.replace(room_calibration, cameras=room_calibration.cameras[:2])
    calibrated = load_room(dump_room(two, root / "calibrated" / "room.toml"))
    settings = {c.id: read_calibration(c.calibration).settings for c in calibrated.cameras}
    return calibrated, truth_room(calibrated, root / "truth", repeats=1, settings=settings)


@pytest.mark.slow
def test_truth_files_hold_the_lens_pose_response_and_falloff(rooms):
    calibrated, truth = rooms
    cam = truth.cameras[0]
    calib = read_calibration(cam.calibration)
    assert calib.settings == read_calibration(calibrated.cameras[0].calibration).settings
    sim = SimCamera(cam.source.profile, camera_id=cam.id)
    assert calib.intrinsics.fx == sim.true_intrinsics.fx
    np.testing.assert_allclose(calib.extrinsics.t_world_from_cam, cam.source.position_m)
    np.testing.assert_allclose(calib.response.inverse, sim.true_inverse_response().inverse)
    # Between the table's angles, out to the image's corner, the falloff is the simulator's.
    corner = image_max_theta_rad(sim.true_intrinsics)
    assert calib.falloff.max_theta_rad > corner
    between = np.radians(np.arange(0.125, math.degrees(corner), 1.0))
    np.testing.assert_allclose(calib.falloff(between), true_falloff(sim, between), rtol=2e-3)


def _labelled_spots(frames):
    """(spot, robot) pairs whose spot lies within 1 px of that robot's true pixel."""
    for frame in frames:
        for spot in frame.obs.spots:
            for robot, px in frame.truth_px.items():
                if np.all(np.isfinite(px)) and math.dist((spot.u_px, spot.v_px), px) < 1.0:
                    yield frame, spot, robot


def _range_at_drive_current(spot, room, robot, obs):
    """The spot's range at the current the robot's code drove its IRED at during the bracket
    (a level code's slot; the spot's one range for on/off codes), None if the bracket spans two
    slots or the camera gave none."""
    if not spot.levels:
        return spot.distance_m
    cycle_ns = room.fusion.identity_cycle_ns
    start_ns = obs.timestamp_ns - (obs.span_ns or 0) // 2
    end_ns = obs.timestamp_ns + (obs.span_ns or 0) // 2
    robot_config = room.robot(robot)
    current_ma = robot_config.current_at_ma(start_ns, cycle_ns)
    if current_ma != robot_config.current_at_ma(end_ns, cycle_ns):
        return None
    for level in spot.levels:
        if abs(level.current_ma - current_ma) < 1e-6:
            return level.distance_m
    return None


@pytest.mark.slow
def test_truth_files_give_rays_on_the_ireds(rooms):
    calibrated, truth = rooms
    still = {
        name: parked(room, 7.0, room.path.with_name("parked-test.toml"))
        for name, room in (("calibrated", calibrated), ("truth", truth))
    }
    cam = truth.cameras[0]
    _, frames = render_two_ways(
        (str(still["calibrated"].path), str(still["truth"].path), cam.id, START_NS, 0.4, 0, 0)
    )
    centre = np.asarray(cam.source.position_m)
    angles_deg, ranges = [], []
    for frame, spot, robot in _labelled_spots(frames):
        ired = still["truth"].robot(robot).position_m(frame.obs.timestamp_ns / 1e9)
        towards = (ired - centre) / np.linalg.norm(ired - centre)
        angles_deg.append(math.degrees(math.acos(min(1.0, float(towards @ spot.ray_world)))))
        distance_m = _range_at_drive_current(spot, still["truth"], robot, frame.obs)
        if distance_m is not None:
            # The step's range is on-axis equivalent: d / sqrt(P(θe)), P = cos θe here.
            cos_e = (centre - ired)[2] / np.linalg.norm(centre - ired)
            ranges.append(distance_m * math.sqrt(cos_e) / np.linalg.norm(ired - centre) - 1)
    assert len(angles_deg) >= 8
    assert math.sqrt(np.mean(np.square(angles_deg))) < 0.002  # ~0.03 px
    assert len(ranges) >= 8 and math.sqrt(np.mean(np.square(ranges))) < 0.05


@pytest.mark.slow
def test_fused_comparison_on_a_small_run(rooms):
    calibrated, truth = rooms
    result = run_fused(calibrated, truth, real_s=0.6, synchronised=True)
    c, t = result["calibrated"], result["truth"]
    assert c["observations"] == t["observations"] > 0  # the same brackets through both
    for key in RATIO_KEYS:
        if c[key] is not None and t[key] is not None:
            assert result["ratio"][key] == pytest.approx(c[key] / t[key])
    assert t["rmse_multi_snapshot_m"] < 0.01
    # Level codes light every slot, the low-current ones dimmer: in this 0.6 s run the calibrated
    # files' snapshot error came out 1.54 times the true files' (1.3-1.5 with on/off codes).
    assert result["ratio"]["rmse_multi_snapshot_m"] < 1.8


def test_ratios_leave_out_what_is_missing():
    got = ratios(
        {"rmse_multi_m": 0.003, "rmse_multi_snapshot_m": 0.002, "rmse_multi_dlt_m": None},
        {"rmse_multi_m": 0.002, "rmse_multi_snapshot_m": 0.0, "rmse_multi_dlt_m": 0.001},
    )
    assert got == {
        "rmse_multi_m": pytest.approx(1.5),
        "rmse_multi_snapshot_m": None,
        "rmse_multi_dlt_m": None,
        "rel_err_single_pct": None,
    }
