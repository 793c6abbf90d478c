"""Tracker: asynchronous cameras, out-of-order brackets, crossing robots, birth and death."""

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from space.fusion.errors import FusionError
from space.fusion.measurement import (
    CameraView,
    _measure_scalar,
    _measure_vector,
    measure,
    measure_rows,
)
from space.fusion.synthetic import NoiseModel, brackets, circle, line, room_cameras
from space.fusion.tracker import Spot, Tracker, TrackerConfig
from space.offaxis import EmitterPattern

CAMERAS = room_cameras()
START_S = 1000.0


def truth_at(trajectories, timestamp_ns):
    t = np.array([timestamp_ns * 1e-9 - START_S])
    return {name: path(t)[0] for name, path in trajectories.items()}


def run(tracker, stream, trajectories, after_s=1.0):
    """Feed ``stream``; per confirmed estimate returned after ``after_s``: (track, robot
    nearest to it, error to that robot, estimate)."""
    rows = []
    for bracket in stream:
        for estimate in tracker.update(bracket.camera_id, bracket.timestamp_ns, bracket.spots):
            if estimate.timestamp_ns * 1e-9 - START_S < after_s:
                continue
            truth = truth_at(trajectories, estimate.timestamp_ns)
            errors = {name: np.linalg.norm(estimate.position_m - p) for name, p in truth.items()}
            nearest = min(errors, key=errors.get)
            rows.append((estimate.track_id, nearest, errors[nearest], estimate))
    return rows


def test_asynchronous_cameras_track_a_moving_robot():
    trajectories = {"r1": circle((3.0, 2.5), 1.2, 12.0, 0.3)}
    stream = brackets(CAMERAS, trajectories, duration_s=8.0, rng=np.random.default_rng(1))
    times = {}
    for bracket in stream:
        times.setdefault(bracket.camera_id, []).append(bracket.timestamp_ns)
    phases = sorted(t[0] % 40_000_000 for t in times.values())
    assert np.min(np.diff(phases)) > 100_000  # the cameras really are not synchronised
    rows = run(Tracker(CAMERAS), stream, trajectories)
    assert {r[0] for r in rows} == {1}  # one track all along
    errors = np.array([r[2] for r in rows])
    assert np.sqrt(np.mean(errors**2)) < 0.004
    # The filter's covariance describes its error (NEES of a 3D position: mean ~3).
    nees = [
        (e.position_m - truth_at(trajectories, e.timestamp_ns)["r1"])
        @ np.linalg.solve(
            e.covariance_m2, e.position_m - truth_at(trajectories, e.timestamp_ns)["r1"]
        )
        for *_, e in rows
    ]
    assert 1.0 < np.mean(nees) < 8.0
    final = rows[-1][3]
    assert set(final.cameras) == {c.id for c in CAMERAS}
    step = 1e-4
    velocity_errors = [
        np.linalg.norm(
            e.velocity_m_s
            - (
                truth_at(trajectories, e.timestamp_ns + 1e5)["r1"]
                - truth_at(trajectories, e.timestamp_ns - 1e5)["r1"]
            )
            / (2 * step)
        )
        for *_, e in rows
    ]
    assert np.mean(velocity_errors) < 0.08  # of 0.63 m/s


def test_estimates_do_not_change_afterwards():
    trajectories = {"r1": circle((3.0, 2.5), 1.2, 12.0, 0.3)}
    stream = brackets(CAMERAS, trajectories, duration_s=1.0, rng=np.random.default_rng(9))
    stream = [stream[i ^ 1] for i in range(len(stream) - 1)]  # every other one arrives late
    tracker = Tracker(CAMERAS)
    kept = []
    for bracket in stream:
        for estimate in tracker.update(bracket.camera_id, bracket.timestamp_ns, bracket.spots):
            kept.append((estimate, estimate.position_m.copy(), estimate.covariance_m2.copy()))
    assert len(kept) > 50
    for estimate, position, covariance in kept:
        np.testing.assert_array_equal(estimate.position_m, position)
        np.testing.assert_array_equal(estimate.covariance_m2, covariance)


def test_late_brackets_are_retrodicted_and_too_late_ones_dropped():
    trajectories = {"r1": circle((3.0, 2.5), 1.2, 12.0, 0.3)}
    stream = brackets(CAMERAS, trajectories, duration_s=6.0, rng=np.random.default_rng(2))
    rng = np.random.default_rng(3)
    # Delivery order: each bracket arrives up to 60 ms late, so many arrive out of order.
    arrival = np.array([b.timestamp_ns for b in stream]) + rng.uniform(0, 60e6, len(stream))
    shuffled = [stream[i] for i in np.argsort(arrival)]
    out_of_order = sum(b.timestamp_ns < a.timestamp_ns for a, b in itertools.pairwise(shuffled))
    assert out_of_order > 50
    in_order_rows = run(Tracker(CAMERAS), stream, trajectories)
    tracker = Tracker(CAMERAS, TrackerConfig(max_lag_s=0.1))
    rows = run(tracker, shuffled, trajectories)
    assert tracker.dropped["late"] == 0
    assert {r[0] for r in rows} == {1}
    rms = np.sqrt(np.mean([r[2] ** 2 for r in rows]))
    rms_in_order = np.sqrt(np.mean([r[2] ** 2 for r in in_order_rows]))
    assert rms < 1.5 * rms_in_order + 0.001
    strict = Tracker(CAMERAS, TrackerConfig(max_lag_s=0.02))
    run(strict, shuffled, trajectories)
    assert strict.dropped["late"] > 0


def test_crossing_robots_keep_their_tracks():
    # r1 and r2 pass 8 cm apart at the same height, at 0.5 m/s each; r3 circles elsewhere.
    trajectories = {
        "r1": line((1.5, 2.54, 0.3), (4.5, 2.54, 0.3), 6.0, depart_s=2.0),
        "r2": line((4.5, 2.46, 0.3), (1.5, 2.46, 0.3), 6.0, depart_s=2.0),
        "r3": circle((3.0, 2.5), 1.9, 25.0, 0.35),
    }
    stream = brackets(
        CAMERAS,
        trajectories,
        duration_s=10.0,
        rng=np.random.default_rng(4),
        noise=NoiseModel(sigma_px=0.15, miss_probability=0.05),
    )
    rows = run(Tracker(CAMERAS), stream, trajectories)
    robots_of_track = {}
    assert rows, "nothing to check"
    for track, robot, error, _ in rows:
        robots_of_track.setdefault(track, set()).add(robot)
        assert error < 0.03
    assert sorted(robots_of_track) == [1, 2, 3]  # no track lost or added on the way
    assert all(len(robots) == 1 for robots in robots_of_track.values())
    crossing_ns = (START_S + 5.0) * 1e9
    near_crossing = [r for r in rows if abs(r[3].timestamp_ns - crossing_ns) < 0.3e9]
    assert {r[1] for r in near_crossing} >= {"r1", "r2"}


def _crossing_errors_m(config: TrackerConfig) -> float:
    """The largest error of two robots passing 5 cm apart, seen at 100 frames a second by
    every camera, whose spots blend within 8 px and are pulled together within 15 px."""
    trajectories = {
        "r1": line((1.5, 2.525, 0.3), (4.5, 2.525, 0.3), 6.0, depart_s=2.0),
        "r2": line((4.5, 2.475, 0.3), (1.5, 2.475, 0.3), 6.0, depart_s=2.0),
    }
    stream = brackets(
        CAMERAS, trajectories, duration_s=8.0, rng=np.random.default_rng(7),
        noise=NoiseModel(sigma_px=0.03), rate_hz=100.0, blend_px=8.0, crowd_px=15.0,
        crowd_pull_px=2.0,
    )  # fmt: skip
    rows = run(Tracker(CAMERAS, config), stream, trajectories)
    assert {r[1] for r in rows} == {"r1", "r2"}
    return max(r[2] for r in rows)


def test_crowded_and_blended_spots_do_not_drag_crossing_tracks_together():
    # Spots 11-15 px apart are two spots, but their centroids are pulled toward each other;
    # taken at frame rate with their small σ they would bend both tracks by centimetres.
    assert _crossing_errors_m(TrackerConfig()) < 0.0025
    assert _crossing_errors_m(TrackerConfig(separated_px=11.0)) > 0.0035


def test_a_dead_stop_keeps_its_track():
    """Full speed to standstill between two brackets: the manoeuvre gate keeps the track."""
    trajectories = {"r1": line((1.5, 2.0, 0.3), (4.5, 2.5, 0.3), 4.0, depart_s=1.0, smooth=False)}
    stream = brackets(CAMERAS, trajectories, duration_s=7.0, rng=np.random.default_rng(8))
    rows = run(Tracker(CAMERAS), stream, trajectories)
    assert {r[0] for r in rows} == {1}
    settled = [r[2] for r in rows if r[3].timestamp_ns * 1e-9 - START_S > 5.5]
    assert max(settled) < 0.005
    resting = [
        np.linalg.norm(r[3].velocity_m_s) for r in rows if r[3].timestamp_ns * 1e-9 - START_S > 6.0
    ]
    assert np.mean(resting) < 0.05


def test_birth_from_one_camera_bearing_and_range():
    trajectories = {"r1": line((2.0, 2.0, 0.3), (2.5, 2.0, 0.3), 4.0)}
    stream = brackets(CAMERAS[:1], trajectories, duration_s=3.0, rng=np.random.default_rng(5))
    tracker = Tracker(CAMERAS, TrackerConfig(confirm_updates=5))
    for bracket in stream[:4]:
        tracker.update(bracket.camera_id, bracket.timestamp_ns, bracket.spots)
    assert tracker.estimates() == []  # tentative until confirmed
    assert len(tracker.estimates(include_tentative=True)) == 1
    rows = run(tracker, stream[4:], trajectories, after_s=0.0)
    assert {r[0] for r in rows} == {1}
    distance = np.linalg.norm(trajectories["r1"](np.array([3.0]))[0] - CAMERAS[0].centre_m)
    assert rows[-1][2] < 0.015 * distance


def test_birth_without_ranges_needs_two_cameras():
    trajectories = {"r1": line((3.0, 2.0, 0.3), (3.3, 2.2, 0.3), 4.0)}
    stream = brackets(CAMERAS, trajectories, duration_s=2.0, rng=np.random.default_rng(6))
    saturated = [
        (
            b.camera_id,
            b.timestamp_ns,
            [
                Spot(s.pixel_px, s.sigma_px, s.range_m, s.sigma_range_m, ("saturated",))
                for s in b.spots
            ],
        )
        for b in stream
    ]
    lonely = Tracker(CAMERAS)
    for camera_id, timestamp_ns, spots in saturated:
        if camera_id == "cam-a":
            lonely.update(camera_id, timestamp_ns, spots)
    assert lonely.estimates(include_tentative=True) == []  # a ray alone fixes no point
    tracker = Tracker(CAMERAS)
    for camera_id, timestamp_ns, spots in saturated:
        tracker.update(camera_id, timestamp_ns, spots)
    estimates = tracker.estimates()
    assert len(estimates) == 1
    truth = truth_at(trajectories, tracker.time_ns)["r1"]
    assert np.linalg.norm(estimates[0].position_m - truth) < 0.005


def test_tracks_coast_then_die_after_the_timeout():
    trajectories = {"r1": circle((3.0, 2.5), 1.0, 10.0, 0.3)}
    stream = brackets(CAMERAS, trajectories, duration_s=3.0, rng=np.random.default_rng(7))
    tracker = Tracker(CAMERAS, TrackerConfig(track_timeout_s=0.5))
    for bracket in stream:
        tracker.update(bracket.camera_id, bracket.timestamp_ns, bracket.spots)
    last = tracker.time_ns
    (coasting,) = tracker.estimates(last + 400_000_000)
    assert coasting.timestamp_ns == last + 400_000_000
    assert np.trace(coasting.covariance_m2) > np.trace(tracker.estimates()[0].covariance_m2)
    assert tracker.estimates(last + 600_000_000) == []
    tracker.update("cam-b", last + 600_000_000, [])
    assert tracker.last_association.died == (1,)
    assert tracker.estimates(include_tentative=True) == []


def test_bad_input_is_reported():
    tracker = Tracker(CAMERAS)
    with pytest.raises(FusionError, match="unknown camera"):
        tracker.update("cam-z", 0, [])
    with pytest.raises(FusionError, match="spot 1"):
        tracker.update(
            "cam-a", 0, [Spot(np.array([10.0, 10.0]), 0.1), Spot(np.array([np.nan, 10.0]), 0.1)]
        )
    with pytest.raises(FusionError, match="spot 0"):
        tracker.update("cam-a", 0, [Spot(np.array([10.0, 10.0]), 0.1, -2.0, 0.1)])
    with pytest.raises(FusionError, match="track_timeout_s"):
        TrackerConfig(track_timeout_s=0)


finite = {"allow_nan": False, "allow_infinity": False}


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 3), st.floats(0.1, 3.0, **finite), st.integers(0, 2**32 - 1))
def test_scalar_and_vector_measurement_models_agree(camera_index, exponent, seed):
    view = CameraView.of(CAMERAS[camera_index])
    rng = np.random.default_rng(seed)
    positions = rng.uniform([-1, -1, -0.5], [7, 6, 3.5], (8, 3))
    axis = np.array([0.0, 0.0, 1.0])
    pattern = EmitterPattern(exponent)
    h1, J1, v1 = _measure_scalar(view, positions, axis, exponent)
    h2, J2, v2 = _measure_vector(view, positions, axis, pattern)
    assert v1.tolist() == v2.tolist()
    front = CAMERAS[camera_index].pose.to_cam(positions)[:, 2] > 0.1
    np.testing.assert_allclose(h1[front], h2[front], rtol=1e-10, atol=1e-8)
    np.testing.assert_allclose(J1[front], J2[front], rtol=1e-8, atol=1e-8)


@pytest.mark.parametrize("count", [3, 30])
def test_measurement_rows_are_the_measurement_arrays(count):
    """The tracker's list form of the model, on the plain-float path (few IREDs, cos^m) and
    on the array path (many IREDs, or another emitter pattern), is the array form."""
    view = CameraView.of(CAMERAS[1])
    positions = np.random.default_rng(count).uniform([0.5, 0.5, 0.0], [5.5, 4.5, 1.0], (count, 3))
    positions[0] = view.centre_m - 0.5 * view.R_cam_from_world[2]  # behind the camera
    axis = np.array([0.0, 0.0, 1.0])
    cos_m = EmitterPattern(1.7)
    for pattern in (cos_m, lambda cos: cos_m(cos)):
        h, J, visible = measure(view, positions, axis, pattern)
        rows, J_rows, visible_rows = measure_rows(view, positions, axis, pattern)
        assert len(rows) == count and all(len(row) == 3 for row in rows)
        assert np.array(rows).tolist() == h.tolist()
        assert J_rows.tolist() == J.tolist()
        assert visible_rows == visible.tolist()
        assert all(type(v) is bool for v in visible_rows)
        assert 0 < sum(visible_rows) < count  # both kinds are compared


def test_rangeless_births_of_two_robots_at_once():
    """Several rays waiting for a partner: pairing one must not compare the others' arrays."""
    trajectories = {
        "r1": line((3.0, 2.0, 0.3), (3.3, 2.2, 0.3), 4.0),
        "r2": line((1.5, 3.5, 0.3), (1.8, 3.2, 0.3), 4.0),
    }
    stream = brackets(CAMERAS, trajectories, duration_s=2.0, rng=np.random.default_rng(7))
    tracker = Tracker(CAMERAS)
    for b in stream:
        rangeless = [Spot(s.pixel_px, s.sigma_px, None, None, ("saturated",)) for s in b.spots]
        tracker.update(b.camera_id, b.timestamp_ns, rangeless)
    truth = truth_at(trajectories, tracker.time_ns)
    estimates = tracker.estimates()
    assert len(estimates) == 2
    assert truth, "nothing to check"
    for robot in truth.values():
        assert min(np.linalg.norm(e.position_m - robot) for e in estimates) < 0.01


def _along_ray_variance(tracker, centre_m):
    (estimate,) = tracker.estimates(include_tentative=True)
    ray = estimate.position_m - centre_m
    ray /= np.linalg.norm(ray)
    return float(ray @ estimate.covariance_m2 @ ray)


def test_pixels_alone_never_make_a_one_camera_track_surer_of_its_distance():
    """A pixel says nothing along its own ray: a track only one camera sees, born from a loose
    range, keeps its variance along that ray through rangeless frames (its sideways motion
    between them is no distance; the filter's linearisation alone took the σ from 2.1 m to
    0.13 m in one frame here), and a range narrows it again."""
    trajectories = {"r1": circle((3.0, 2.5), 1.2, 6.0, 0.3)}
    stream = brackets(CAMERAS[:1], trajectories, duration_s=1.0, rng=np.random.default_rng(7))
    tracker = Tracker(CAMERAS)
    centre = CAMERAS[0].centre_m
    first = stream[0]
    loose = [Spot(s.pixel_px, s.sigma_px, s.range_m, 0.2 * s.range_m) for s in first.spots]
    tracker.update(first.camera_id, first.timestamp_ns, loose)
    variances = [_along_ray_variance(tracker, centre)]
    for bracket in stream[1:10]:
        bearings = [Spot(s.pixel_px, s.sigma_px) for s in bracket.spots]
        tracker.update(bracket.camera_id, bracket.timestamp_ns, bearings)
        variances.append(_along_ray_variance(tracker, centre))
    assert all(b >= 0.95 * a for a, b in itertools.pairwise(variances)), variances
    assert variances[-1] >= 0.9 * variances[0]
    ranged = stream[10]
    tracker.update(ranged.camera_id, ranged.timestamp_ns, ranged.spots)
    assert _along_ray_variance(tracker, centre) < 0.01 * variances[-1]
