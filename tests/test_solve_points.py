"""Batch point solver: ``solve_points`` gives ``solve_point``'s solutions on the same inputs."""

import numpy as np
import pytest

from space.fusion.errors import FusionError
from space.fusion.range_model import no_correction
from space.fusion.solver import (
    PointObservation,
    solve_point,
    solve_points,
    stack_observations,
)
from space.fusion.synthetic import NoiseModel, observe_point, room_cameras
from space.geometry import CameraModel, Pose

CAMERAS = room_cameras()
LOW, HIGH = np.array([0.5, 0.5, 0.1]), np.array([5.5, 4.5, 1.0])
OFF_PX = np.array([25.0, -18.0])  # an outlier's pixel error


def mixed_points(seed: int, count: int):
    """(observation lists, height priors) of every kind: several cameras with and without
    ranges, one camera with a range or only a height prior, per-observation σ, an outlier
    among three or more cameras, a range that is off."""
    rng = np.random.default_rng(seed)
    lists, heights = [], []
    for k in range(count):
        point = rng.uniform(LOW, HIGH)
        noise = NoiseModel(sigma_px=float(rng.uniform(0.05, 0.5)))
        obs = observe_point(CAMERAS, point, rng, noise, with_range=k % 3 != 0)
        obs = [
            PointObservation(o.camera, o.pixel_px, o.sigma_px * rng.uniform(0.5, 2.0), o.range_m,
                             o.sigma_range_m)
            for o in obs
        ]  # fmt: skip
        kind = k % 6
        if kind == 1:
            obs = obs[:1]
        elif kind == 2 and len(obs) >= 3:
            o = obs[0]
            obs[0] = PointObservation(o.camera, o.pixel_px + 25.0, o.sigma_px, o.range_m,
                                      o.sigma_range_m)  # fmt: skip
        elif kind == 3 and obs[0].range_m is not None:
            o = obs[0]
            obs[0] = PointObservation(o.camera, o.pixel_px, o.sigma_px, o.range_m * 1.3,
                                      o.sigma_range_m)  # fmt: skip
        elif kind == 4:
            obs = [PointObservation(o.camera, o.pixel_px, o.sigma_px) for o in obs[:1]]
        lists.append(obs)
        heights.append(point[2] + rng.normal(0, 0.005) if k % 2 == 0 or kind == 4 else np.nan)
    return lists, np.array(heights)


def assert_same(reference, batch, index, tolerance_m=1e-9):
    got = batch.solution(index)
    assert np.max(np.abs(got.position_m - reference.position_m)) <= tolerance_m
    assert got.cameras == reference.cameras
    assert np.array_equal(got.inliers, reference.inliers)
    assert np.array_equal(got.ranges_used, reference.ranges_used)
    assert got.ok == reference.ok
    assert got.cost == pytest.approx(reference.cost, rel=1e-6, abs=1e-9)
    np.testing.assert_allclose(got.covariance_m2, reference.covariance_m2, rtol=1e-5, atol=1e-15)
    np.testing.assert_allclose(got.residuals, reference.residuals, rtol=1e-5, atol=1e-6)


def compare(lists, heights, tolerance_m=1e-9, cameras=CAMERAS, **kwargs):
    batch = solve_points(cameras, *stack_observations(cameras, lists), height_prior_m=heights,
                         **kwargs)  # fmt: skip
    initial = kwargs.pop("initial_m", None)
    for i, obs in enumerate(lists):
        height = None if np.isnan(heights[i]) else float(heights[i])
        start = None if initial is None else initial[i]
        try:
            reference = solve_point(obs, height_prior_m=height, initial_m=start, **kwargs)
        except FusionError as error:
            assert not batch.solved[i]
            assert np.all(np.isnan(batch.position_m[i]))
            assert batch.message[i] == str(error)
            with pytest.raises(FusionError):
                batch.solution(i)
            continue
        assert batch.solved[i], batch.message[i]
        assert_same(reference, batch, i, tolerance_m)
    return batch


@pytest.mark.parametrize(
    ("loss", "tolerance_m"),
    # Cauchy: least_squares stops on its cost tolerance (ftol) up to about 1e-9 m short of
    # the minimum on these points (1.0e-9 m seen, where the batch's cost is the lower). Not
    # arctan: see solve_points on non-convex losses after a search for a start.
    [("huber", 1e-9), ("linear", 1e-9), ("soft_l1", 1e-9), ("cauchy", 5e-9)],
)
def test_same_solutions_as_solve_point(loss, tolerance_m):
    lists, heights = mixed_points(7, 48)
    batch = compare(lists, heights, tolerance_m, loss=loss, loss_scale=2.5)
    assert batch.solved.sum() >= 40
    # The outliers were found as solve_point finds them.
    assert not np.all(batch.inliers[batch.present])


def hall_points(seed: int, count: int):
    """(cameras, observation lists) in the shipped hall (16 cameras on the walls and the
    ceiling): points seen by many cameras, some by one only, some with one camera's pixel
    25 px off, some with two cameras' pixels off, some without ranges."""
    from space.apps.bench.fusion_synthetic import room_path, synthetic_cameras
    from space.config import load_room

    room = load_room(room_path("hall"))
    cameras = list(synthetic_cameras(room).values())
    rng = np.random.default_rng(seed)
    low = np.array([0.1 * room.size_m[0], 0.1 * room.size_m[1], 0.1])
    high = np.array([0.9 * room.size_m[0], 0.9 * room.size_m[1], 1.0])
    lists = []
    while len(lists) < count:
        k = len(lists)
        ranged = k % 5 != 4 or k % 4 == 1  # one camera needs its range
        obs = observe_point(cameras, rng.uniform(low, high), rng, with_range=ranged)
        if len(obs) < 5:
            continue
        if k % 4 == 1:
            obs = obs[:1]
        elif k % 4 in (2, 3):
            for i in range(k % 4 - 1):  # one outlier, or two on different cameras
                o = obs[2 * i]
                obs[2 * i] = PointObservation(o.camera, o.pixel_px + OFF_PX, o.sigma_px,
                                              o.range_m, o.sigma_range_m)  # fmt: skip
        lists.append(obs)
    return cameras, lists


def test_same_solutions_in_the_hall():
    cameras, lists = hall_points(3, 32)
    batch = compare(lists, np.full(len(lists), np.nan), cameras=cameras)
    assert batch.solved.all()
    assert batch.searched.sum() >= 12  # the outliers send their points to the pair search
    for i in range(2, len(lists), 4):  # each outlier found, its point's other pixels kept
        slots = np.nonzero(batch.present[i])[0]
        assert not batch.inliers[i, slots[0]] and batch.inliers[i, slots[1]]
    assert batch.message.count("") == len(lists)


def test_same_solutions_with_options():
    lists, heights = mixed_points(11, 24)
    options = dict(emitter_pattern=no_correction, gate_probability=0.99, sigma_height_m=0.05)
    batch = compare(lists, heights, **options)
    near = np.where(batch.solved[:, None], batch.position_m + 1e-4, 1.0)  # a start 0.17 mm off
    compare(lists, heights, initial_m=near, **options)


def test_degenerate_points_have_defined_outcomes():
    up = CameraModel("up", CAMERAS[0].intrinsics, Pose.look_at((3.0, 2.5, 0.5), (3.0, 2.6, 3.0)))
    cameras = [*CAMERAS, up, CAMERAS[1]]  # cam-b fills two slots
    pixel = np.array([640.0, 512.0])
    point = np.array([3.0, 2.5, 0.5])
    seen = observe_point(CAMERAS, point, np.random.default_rng(1), with_range=False)
    lists = [
        [],  # nothing seen
        [PointObservation(CAMERAS[0], pixel, 0.1)],  # one camera, no range, no prior
        [PointObservation(up, pixel, 0.1)],  # looking up: the prior's plane is behind it
        seen,
        [PointObservation(CAMERAS[1], pixel, 0.1), PointObservation(CAMERAS[1], pixel, 0.1)],
    ]
    heights = np.array([np.nan, np.nan, 0.3, np.nan, np.nan])
    batch = solve_points(cameras, *stack_observations(cameras, lists), height_prior_m=heights)
    assert batch.solved.tolist() == [False, False, False, True, False]
    assert batch.message[0] == "solve_point: no observations"
    assert "does not fix a 3D point" in batch.message[1]
    assert batch.message[2] == "observations do not fix a 3D point (no usable pair or range)"
    for i, obs in enumerate(lists):
        if not batch.solved[i]:
            height = None if np.isnan(heights[i]) else heights[i]
            with pytest.raises(FusionError, match=r"fix a 3D point|no observations"):
                solve_point(obs, height_prior_m=height)
    assert np.linalg.norm(batch.position_m[3] - point) < 0.01
    empty = solve_points(CAMERAS, np.zeros((0, 4, 2)), 0.1)
    assert len(empty) == 0


def test_unusable_arguments_are_named():
    pixels = np.full((3, 4, 2), 100.0)
    with pytest.raises(FusionError, match=r"point 1, slot 2: sigma_px must be > 0"):
        sigma = np.full((3, 4), 0.1)
        sigma[1, 2] = 0.0
        solve_points(CAMERAS, pixels, sigma)
    with pytest.raises(FusionError, match="range_m and sigma_range_m go together"):
        solve_points(CAMERAS, pixels, 0.1, np.full((3, 4), 2.0), None)
    with pytest.raises(FusionError, match=r"pixels_px has shape \(3, 3, 2\)"):
        solve_points(CAMERAS, pixels[:, :3], 0.1)
    bad = pixels.copy()
    bad[2, 0, 1] = np.inf
    with pytest.raises(FusionError, match="point 2, slot 0: pixel_px"):
        solve_points(CAMERAS, bad, 0.1)
    with pytest.raises(FusionError, match="loss"):
        solve_points(CAMERAS, pixels, 0.1, loss="square")


def test_the_solver_bench_prints_every_figure_beside_its_baselines(capsys) -> None:
    import json

    from space.apps.cli import main

    argv = ["bench", "solver", "--json", "--points", "40", "--reference-points", "6"]
    assert main([*argv, "--repeats", "1"]) == 0
    result = json.loads(capsys.readouterr().out)
    for key in ("solve_point_us", "solve_points_us", "dlt_us", "dlt_batched_us"):
        assert result[key] > 0
    assert result["points"] == 40 and result["not_solved"] == 0
    assert result["max_difference_m"] <= 1e-9
    assert result["speedup_over_solve_point"] == pytest.approx(
        result["solve_point_us"] / result["solve_points_us"]
    )
