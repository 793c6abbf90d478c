"""Camera geometry: projection against OpenCV, round trips, and swapped conventions failing."""

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from space.errors import CalibrationError
from space.geometry import CameraModel, GeometryError, Intrinsics, Pose

finite = {"allow_nan": False, "allow_infinity": False}


@st.composite
def intrinsics(draw) -> Intrinsics:
    width, height = draw(st.sampled_from([(640, 480), (1280, 1024), (1920, 1080)]))
    f = draw(st.floats(0.7, 1.5, **finite)) * width
    distortion = [
        draw(st.floats(-0.15, 0.1, **finite)),
        draw(st.floats(-0.02, 0.08, **finite)),
        draw(st.floats(-1e-3, 1e-3, **finite)),
        draw(st.floats(-1e-3, 1e-3, **finite)),
        draw(st.floats(-0.02, 0.02, **finite)),
    ]
    return Intrinsics(
        fx=f,
        fy=f * draw(st.floats(0.98, 1.02, **finite)),
        cx=width / 2 + draw(st.floats(-20, 20, **finite)),
        cy=height / 2 + draw(st.floats(-20, 20, **finite)),
        distortion=np.array(distortion),
        width=width,
        height=height,
    )


@st.composite
def cameras(draw) -> CameraModel:
    position = np.array(
        [
            draw(st.floats(-5, 5, **finite)),
            draw(st.floats(-5, 5, **finite)),
            draw(st.floats(1.0, 4.0, **finite)),
        ]
    )
    bearing = draw(st.floats(0, 2 * math.pi, **finite))
    reach = draw(st.floats(0.5, 6.0, **finite))
    drop = draw(st.floats(0.5, 4.0, **finite))
    target = position + np.array([reach * math.cos(bearing), reach * math.sin(bearing), -drop])
    return CameraModel("cam", draw(intrinsics()), Pose.look_at(position, target))


def simple_camera(position=(0.0, 0.0, 3.0), target=(2.0, 1.0, 0.0), distortion=None):
    k = Intrinsics(
        900.0,
        902.0,
        641.0,
        509.0,
        np.array(distortion or [-0.1, 0.03, 2e-4, -1e-4, 0.0]),
        1280,
        1024,
    )
    return CameraModel("cam-a", k, Pose.look_at(position, target))


@settings(max_examples=60, deadline=None)
@given(cameras(), st.data())
def test_project_matches_opencv(camera, data):
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    points = camera.centre_m + rng.normal(0, 3, (20, 3))
    pixels, _ = camera.project(points)
    rvec, tvec = camera.pose.to_opencv()
    reference, _ = cv2.projectPoints(
        points, rvec, tvec, camera.intrinsics.K, camera.intrinsics.distortion
    )
    in_front = camera.pose.to_cam(points)[:, 2] > 0
    np.testing.assert_allclose(pixels[in_front], reference.reshape(-1, 2)[in_front], atol=1e-6)


@settings(max_examples=60, deadline=None)
@given(cameras(), st.data())
def test_pixel_ray_point_pixel_round_trip(camera, data):
    k = camera.intrinsics
    u = data.draw(st.floats(0, k.width - 1, **finite))
    v = data.draw(st.floats(0, k.height - 1, **finite))
    depth_m = data.draw(st.floats(0.3, 12.0, **finite))
    ray = camera.rays_world(np.array([[u, v]]))
    assert np.isclose(np.linalg.norm(ray), 1.0)
    point = camera.centre_m + depth_m * ray[0]
    pixel, visible = camera.project(point)
    assert visible[0]
    np.testing.assert_allclose(pixel[0], [u, v], atol=1e-6)


@settings(max_examples=60, deadline=None)
@given(cameras(), st.data())
def test_point_pixel_ray_points_back(camera, data):
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    axis = camera.optical_axis_world
    points = camera.centre_m + axis * rng.uniform(1, 8, (30, 1)) + rng.normal(0, 1.0, (30, 3))
    pixels, visible = camera.project(points)
    if not visible.any():
        return
    rays = camera.rays_world(pixels[visible])
    direction = points[visible] - camera.centre_m
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    np.testing.assert_allclose(rays, direction, atol=1e-8)


@settings(max_examples=40, deadline=None)
@given(cameras(), st.data())
def test_jacobian_matches_finite_differences(camera, data):
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    points = camera.centre_m + camera.optical_axis_world * rng.uniform(1, 6, (10, 1))
    points += rng.normal(0, 0.5, points.shape)
    _, jac, _ = camera.project_jacobian(points)
    step = 1e-6
    numeric = np.stack(
        [
            (camera.project(points + step * e)[0] - camera.project(points - step * e)[0])
            / (2 * step)
            for e in np.eye(3)
        ],
        axis=-1,
    )
    in_front = camera.pose.to_cam(points)[:, 2] > 0.2
    np.testing.assert_allclose(jac[in_front], numeric[in_front], rtol=1e-5, atol=1e-3)


@settings(max_examples=40, deadline=None)
@given(cameras())
def test_pose_round_trips(camera):
    pose = camera.pose
    points = np.random.default_rng(0).normal(0, 4, (10, 3))
    np.testing.assert_allclose(pose.to_world(pose.to_cam(points)), points, atol=1e-12)
    inverse = pose.inverse()
    np.testing.assert_allclose(inverse.R_world_from_cam, pose.R_cam_from_world)
    np.testing.assert_allclose(
        inverse.inverse().t_world_from_cam, pose.t_world_from_cam, atol=1e-12
    )
    again = Pose.from_opencv(*pose.to_opencv())
    np.testing.assert_allclose(again.R_world_from_cam, pose.R_world_from_cam, atol=1e-12)
    np.testing.assert_allclose(again.t_world_from_cam, pose.t_world_from_cam, atol=1e-12)


def test_look_at_centres_target_with_z_up_in_the_image():
    camera = simple_camera()
    target = np.array([2.0, 1.0, 0.0])
    pixel, visible = camera.project(target)
    assert visible[0]
    np.testing.assert_allclose(pixel[0], [641.0, 509.0], atol=1e-9)  # distortion is 0 at r = 0
    above, _ = camera.project(target + np.array([0, 0, 0.3]))
    assert above[0, 1] < pixel[0, 1] - 10  # higher in the room is higher in the image (v smaller)
    np.testing.assert_allclose(camera.centre_m, [0, 0, 3])
    R = camera.pose.R_world_from_cam
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    # the camera's x axis (image right) has no vertical component for a level camera
    assert abs(R[2, 0]) < 1e-12


@pytest.mark.parametrize(
    "swap",
    [
        lambda pose: Pose(pose.R_cam_from_world, pose.t_world_from_cam),  # rotation inverted
        lambda pose: Pose(pose.R_world_from_cam, pose.t_cam_from_world),  # translation inverted
        lambda pose: pose.inverse(),  # both
    ],
    ids=["rotation", "translation", "both"],
)
def test_swapped_frames_are_detected(swap):
    """Using cam_from_world where world_from_cam is expected sends the target elsewhere."""
    camera = simple_camera()
    target = np.array([2.0, 1.0, 0.0])
    swapped = CameraModel(camera.id, camera.intrinsics, swap(camera.pose))
    right, _ = camera.project(target)
    wrong, visible = swapped.project(target)
    assert not visible[0] or np.linalg.norm(wrong - right) > 100


def test_another_cameras_pose_misses_the_point():
    a = simple_camera((0.0, 0.0, 3.0), (2.0, 1.0, 0.0))
    b = simple_camera((4.0, 0.0, 3.0), (2.0, 1.0, 0.0))
    point = np.array([2.3, 1.2, 0.4])
    pixel_a, _ = a.project(point)
    wrong_ray = b.rays_world(pixel_a)[0]
    to_point = point - b.centre_m
    miss_m = np.linalg.norm(to_point - (to_point @ wrong_ray) * wrong_ray)
    assert miss_m > 0.5
    right_ray = a.rays_world(pixel_a)[0]
    to_point = point - a.centre_m
    assert np.linalg.norm(to_point - (to_point @ right_ray) * right_ray) < 1e-9


def test_visibility_mask():
    camera = simple_camera()
    axis = camera.optical_axis_world
    points = np.array(
        [
            camera.centre_m + 3 * axis,  # in view
            camera.centre_m - 3 * axis,  # behind
            camera.centre_m + 3 * axis + 5 * camera.pose.R_world_from_cam[:, 0],  # off to the right
        ]
    )
    _, visible = camera.project(points)
    assert visible.tolist() == [True, False, False]


def test_points_beyond_the_distortion_fold_are_not_visible():
    # Strong barrel distortion folds back: far off-axis points would land inside the image.
    camera = simple_camera(distortion=[-0.45, 0.0, 0.0, 0.0, 0.0])
    r = 1.35  # beyond the fold at r = 1/sqrt(3 · 0.45) ≈ 0.86; r(1 − 0.45 r²) ≈ 0.24 again
    point_cam = np.array([[r, 0.0, 1.0]]) * 2.0
    pixel, visible = camera.project(camera.pose.to_world(point_cam))
    assert camera.intrinsics.inside(pixel)[0]  # the polynomial alone would call it visible
    assert not visible[0]


def test_off_axis_angle():
    camera = simple_camera(distortion=[0.0] * 5)
    pixels = np.array([[641.0, 509.0], [641.0 + 900.0, 509.0], [641.0, 509.0 - 902.0 * 0.5]])
    angles = camera.off_axis_angle(pixels)
    np.testing.assert_allclose(angles, [0.0, math.pi / 4, math.atan(0.5)], atol=1e-9)


def test_rays_and_off_axis_angles_from_one_undistortion_are_the_two_calls():
    """The rays and θc of one pass over the pixels are exactly what rays_world and
    off_axis_angle give apart (a distorted lens, a rotated pose)."""
    camera = CameraModel(
        "c", simple_camera(distortion=[-0.3, 0.1, 1e-3, -2e-3, 0.0]).intrinsics,
        Pose.look_at(np.array([1.0, -2.0, 2.5]), np.array([2.0, 1.0, 0.5])),
    )  # fmt: skip
    pixels = np.random.default_rng(4).uniform([0.0, 0.0], [1280.0, 1024.0], (50, 2))
    rays, angles = camera.rays_and_off_axis(pixels)
    assert np.array_equal(rays, camera.rays_world(pixels))
    assert np.array_equal(angles, camera.off_axis_angle(pixels))
    assert not np.array_equal(rays, camera.rays_cam(pixels))  # the room frame, not the camera's


def test_bad_input_is_reported():
    k = simple_camera().intrinsics
    with pytest.raises(CalibrationError, match="distortion"):
        Intrinsics(900, 900, 640, 512, np.zeros(4), 1280, 1024)
    with pytest.raises(CalibrationError, match="fx"):
        Intrinsics(-900, 900, 640, 512, np.zeros(5), 1280, 1024)
    with pytest.raises(CalibrationError, match="not a rotation"):
        Pose(np.diag([1.0, 1.0, -1.0]), np.zeros(3))
    with pytest.raises(GeometryError, match="parallel"):
        Pose.look_at((0, 0, 3), (0, 0, 0))
    camera = CameraModel("c", k, Pose.look_at((0, 0, 3), (1, 0, 0)))
    with pytest.raises(GeometryError, match=r"shape \(N, 3\)"):
        camera.project(np.zeros((4, 2)))
    with pytest.raises(GeometryError, match="finite"):
        camera.rays_world(np.array([[np.nan, 3.0]]))
