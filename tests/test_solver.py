"""Point solver: known points -> noisy observations -> solved points within their covariance."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from space.fusion.errors import FusionError
from space.fusion.range_model import (
    default_pattern,
    distance_from_range,
    no_correction,
    predict_range,
)
from space.fusion.solver import PointObservation, solve_point, triangulate_dlt
from space.fusion.synthetic import NoiseModel, observe_point, room_cameras
from space.geometry import CameraModel, Pose
from space.offaxis import EmitterPattern

CAMERAS = room_cameras()
LOW, HIGH = np.array([0.5, 0.5, 0.1]), np.array([5.5, 4.5, 1.0])


NOISE = NoiseModel(sigma_px=0.2)


def draws(seed: int, count: int, cameras=CAMERAS, noise=NOISE, minimum=2):
    """(truth, observations) pairs for random IRED positions seen by >= ``minimum`` cameras."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < count:
        point = rng.uniform(LOW, HIGH)
        observations = observe_point(cameras, point, rng, noise)
        if len(observations) >= minimum:
            out.append((point, observations))
    return out


def chi2_of(solution, truth):
    error = solution.position_m - truth
    return float(error @ np.linalg.solve(solution.covariance_m2, error))


def test_multi_camera_errors_match_covariance():
    values = []
    for truth, observations in draws(1, 150):
        solution = solve_point(observations)
        assert solution.ok, solution.message
        assert solution.inliers.all()
        values.append(chi2_of(solution, truth))
    values = np.array(values)
    # χ²(3): mean 3 (σ of a 150-draw mean ≈ 0.2), 95 % below 7.81.
    assert 2.5 < values.mean() < 3.5
    assert 0.90 < np.mean(values < 7.81) <= 1.0


def test_single_camera_gives_a_point_from_bearing_and_range():
    values, relative = [], []
    for truth, observations in draws(2, 120, cameras=CAMERAS[:1], minimum=1):
        solution = solve_point(observations)
        assert solution.ok, solution.message
        values.append(chi2_of(solution, truth))
        distance = np.linalg.norm(truth - CAMERAS[0].centre_m)
        relative.append(np.linalg.norm(solution.position_m - truth) / distance)
    assert 2.4 < np.mean(values) < 3.6
    # 1 % range noise dominates: the error is about 1 % of the distance, never far beyond.
    assert 0.005 < np.sqrt(np.mean(np.square(relative))) < 0.015
    assert max(relative) < 0.05


def test_single_camera_needs_the_emitter_pattern():
    """Ranges are on-axis equivalents; taking them as distances is wrong by the pattern."""
    with_pattern, without = [], []
    for truth, observations in draws(3, 40, cameras=CAMERAS[:1], minimum=1):
        with_pattern.append(chi2_of(solve_point(observations), truth))
        without.append(chi2_of(solve_point(observations, emitter_pattern=no_correction), truth))
    assert np.median(with_pattern) < 5
    assert np.median(without) > 100


def test_weighted_solution_beats_dlt_when_cameras_differ():
    noisy = NoiseModel(sigma_px=2.0)
    rng = np.random.default_rng(4)
    solver_sq, dlt_sq = [], []
    for truth, observations in draws(4, 120):
        # cam-a is much noisier than the others, and says so in its sigma.
        observations = [
            PointObservation(
                o.camera,
                o.pixel_px + rng.normal(0, noisy.sigma_px, 2),
                math.hypot(0.2, noisy.sigma_px),
                o.range_m,
                o.sigma_range_m,
            )
            if o.camera.id == "cam-a"
            else o
            for o in observations
        ]
        solution = solve_point(observations)
        dlt = triangulate_dlt(
            [o.camera for o in observations], np.array([o.pixel_px for o in observations])
        )
        solver_sq.append(np.sum((solution.position_m - truth) ** 2))
        dlt_sq.append(np.sum((dlt - truth) ** 2))
    assert np.sqrt(np.mean(solver_sq)) < 0.8 * np.sqrt(np.mean(dlt_sq))


def test_ranges_condition_a_narrow_baseline():
    """Two cameras 2 cm apart triangulate depth poorly; their ranges fix it."""
    target = np.array([3.0, 2.5, 0.3])
    pair = [
        CameraModel(name, CAMERAS[0].intrinsics, Pose.look_at((x, 0.2, 2.8), target))
        for name, x in (("left", 0.2), ("right", 0.22))
    ]
    with_range, bearing_only = [], []
    for truth, observations in draws(5, 40, cameras=pair):
        bare = [PointObservation(o.camera, o.pixel_px, o.sigma_px) for o in observations]
        a, b = solve_point(observations), solve_point(bare)
        assert np.trace(a.covariance_m2) < 0.5 * np.trace(b.covariance_m2)
        with_range.append(np.sum((a.position_m - truth) ** 2))
        bearing_only.append(np.sum((b.position_m - truth) ** 2))
    assert np.mean(with_range) < 0.5 * np.mean(bearing_only)


@pytest.mark.parametrize("loss", ["huber", "soft_l1"])
def test_one_wrong_spot_is_rejected(loss):
    rng = np.random.default_rng(6)
    for truth, observations in draws(6, 20, minimum=4):
        bad = int(rng.integers(len(observations)))
        o = observations[bad]
        observations[bad] = PointObservation(
            o.camera,
            o.pixel_px + rng.choice([-1, 1], 2) * rng.uniform(25, 80, 2),
            o.sigma_px,
            o.range_m,
            o.sigma_range_m,
        )
        solution = solve_point(observations, loss=loss)
        assert solution.ok
        expected = np.ones(len(observations), dtype=bool)
        expected[bad] = False
        assert solution.inliers.tolist() == expected.tolist()
        assert o.camera.id not in solution.cameras_used
        assert chi2_of(solution, truth) < 16.3  # χ²(3) 99.9 %
        assert np.linalg.norm(solution.residuals[bad, :2]) > 20


def test_height_prior_fixes_a_single_bearing():
    for truth, observations in draws(7, 20, cameras=CAMERAS[1:2], minimum=1):
        bare = [PointObservation(o.camera, o.pixel_px, o.sigma_px) for o in observations]
        with pytest.raises(FusionError, match="one camera"):
            solve_point(bare)
        solution = solve_point(bare, height_prior_m=float(truth[2]), sigma_height_m=0.005)
        assert solution.ok
        assert abs(solution.position_m[2] - truth[2]) < 0.02
        assert chi2_of(solution, truth) < 16.3


def test_height_prior_pulls_towards_it():
    truth, observations = draws(8, 1)[0]
    free = solve_point(observations)
    held = solve_point(observations, height_prior_m=truth[2] + 0.05, sigma_height_m=1e-4)
    assert abs(held.position_m[2] - (truth[2] + 0.05)) < 1e-3
    assert abs(free.position_m[2] - truth[2]) < 0.01
    assert held.covariance_m2[2, 2] < free.covariance_m2[2, 2]


def test_dlt_is_exact_without_noise():
    truth = np.array([2.2, 3.1, 0.4])
    pixels = np.array([camera.project(truth)[0][0] for camera in CAMERAS])
    np.testing.assert_allclose(triangulate_dlt(CAMERAS, pixels), truth, atol=1e-9)


def test_initial_guess_is_used_and_refined():
    truth, observations = draws(9, 1)[0]
    solution = solve_point(observations, initial_m=truth + np.array([0.3, -0.2, 0.1]))
    assert np.linalg.norm(solution.position_m - truth) < 0.01


def test_bad_input_is_reported():
    camera = CAMERAS[0]
    with pytest.raises(FusionError, match="no observations"):
        solve_point([])
    with pytest.raises(FusionError, match="pixel_px"):
        PointObservation(camera, np.array([np.nan, 1.0]), 0.1)
    with pytest.raises(FusionError, match="sigma_px"):
        PointObservation(camera, np.array([1.0, 1.0]), 0.0)
    with pytest.raises(FusionError, match="go together"):
        PointObservation(camera, np.array([1.0, 1.0]), 0.1, range_m=3.0)
    with pytest.raises(FusionError, match="range_m must be > 0"):
        PointObservation(camera, np.array([1.0, 1.0]), 0.1, range_m=-3.0, sigma_range_m=0.1)
    _, observations = draws(10, 1)[0]
    with pytest.raises(FusionError, match="loss"):
        solve_point(observations, loss="square")
    with pytest.raises(FusionError, match="two or more"):
        triangulate_dlt(CAMERAS[:1], np.array([[600.0, 500.0]]))


finite = {"allow_nan": False, "allow_infinity": False}


@settings(max_examples=60, deadline=None)
@given(
    st.floats(0.05, 3.0, **finite),  # pattern exponent
    st.floats(-2.5, 2.5, **finite),
    st.floats(-2.5, 2.5, **finite),
    st.floats(-1.5, 2.0, **finite),
)
def test_range_model_inverts_and_differentiates(exponent, dx, dy, dz):
    pattern = EmitterPattern(exponent)
    centre = np.array([0.2, 0.2, 2.8])
    point = np.array([[3.0 + dx, 2.5 + dy, 0.3 + dz]])
    axis = np.array([0.0, 0.0, 1.0])
    ray = (point - centre) / np.linalg.norm(point - centre)
    ranges, gradient = predict_range(point, centre, axis, pattern)
    distance = distance_from_range(ranges, ray, axis, pattern)
    if -(ray[0] @ axis) > 0.05:  # away from the clamp near θe = 90°
        np.testing.assert_allclose(distance, np.linalg.norm(point - centre), rtol=1e-12)
    step = 1e-6
    numeric = [
        (
            predict_range(point + step * e, centre, axis, pattern)[0]
            - predict_range(point - step * e, centre, axis, pattern)[0]
        )[0]
        / (2 * step)
        for e in np.eye(3)
    ]
    np.testing.assert_allclose(gradient[0], numeric, rtol=1e-5, atol=1e-6)
    # Any callable pattern gives the same through numerical differentiation.
    generic = lambda theta: np.maximum(np.cos(theta), 0.0) ** exponent  # noqa: E731
    other_ranges, other_gradient = predict_range(point, centre, axis, generic)
    np.testing.assert_allclose(other_ranges, ranges, rtol=1e-12)
    np.testing.assert_allclose(other_gradient, gradient, rtol=1e-4, atol=1e-6)


def test_default_pattern_halves_at_60_degrees():
    assert default_pattern()(np.array(math.radians(60.0))) == pytest.approx(0.5)


def test_an_outlying_range_is_left_out_and_its_pixel_kept():
    for truth, observations in draws(12, 10, minimum=2):
        o = observations[0]
        observations[0] = PointObservation(
            o.camera, o.pixel_px, o.sigma_px, o.range_m * 1.3, o.sigma_range_m
        )
        solution = solve_point(observations)
        assert solution.ok
        assert solution.inliers.all()  # the pixel is still used
        assert not solution.ranges_used[0]
        assert solution.ranges_used[1:].all()
        assert chi2_of(solution, truth) < 16.3


def test_two_cameras_whose_rays_miss_keep_both():
    """With two cameras, rays that miss by more than their σ say neither is wrong: both stay
    in and the solution is their triangulation, not one camera's bearing × range."""
    rng = np.random.default_rng(13)
    for _, observations in draws(13, 10, cameras=CAMERAS[:2], minimum=2):
        shifted = [
            PointObservation(
                o.camera, o.pixel_px + rng.normal(0, 0.3, 2), 0.01, o.range_m, o.sigma_range_m
            )
            for o in observations
        ]
        solution = solve_point(shifted)
        assert solution.inliers.all()
        dlt = triangulate_dlt([o.camera for o in shifted], np.array([o.pixel_px for o in shifted]))
        assert np.linalg.norm(solution.position_m - dlt) < 0.005
