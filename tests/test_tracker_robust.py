"""Tracker refinements: per-axis process noise, robust updates, the height prior of bound
tracks, and IREDs that blend into one spot in one camera."""

import numpy as np

from space.fusion.motion import process_noise
from space.fusion.synthetic import NoiseModel, brackets, circle, line, room_cameras
from space.fusion.tracker import Spot, Tracker, TrackerConfig

CAMERAS = room_cameras()
START_S = 1000.0


def truth(trajectories, name, timestamp_ns):
    return trajectories[name](np.array([timestamp_ns * 1e-9 - START_S]))[0]


def test_process_noise_per_axis():
    scalar = process_noise(0.1, 4.0)
    per_axis = process_noise(0.1, np.array([4.0, 4.0, 0.01]))
    np.testing.assert_allclose(per_axis[:2, :2], scalar[:2, :2])
    assert per_axis[2, 2] == scalar[2, 2] * 0.01 / 4.0
    assert per_axis[2, 5] == scalar[2, 5] * 0.01 / 4.0
    np.testing.assert_allclose(per_axis, per_axis.T)


def _settled_tracker(config, trajectories, seconds=3.0, cameras=CAMERAS, **kwargs):
    tracker = Tracker(cameras, config, **kwargs)
    stream = brackets(cameras, trajectories, duration_s=seconds, rng=np.random.default_rng(3))
    for b in stream:
        tracker.update(b.camera_id, b.timestamp_ns, b.spots)
    return tracker, stream


def test_a_robust_loss_moves_a_track_less_for_an_outlying_range():
    trajectories = {"r1": line((3.0, 2.5, 0.3), (3.0, 2.5, 0.3), 1.0)}  # standing still
    pull = {}
    for loss in ("linear", "huber", "cauchy"):
        after = []
        for factor in (1.0, 1.05):  # as measured, and ~4σ long: an outlier inside the gate
            tracker, stream = _settled_tracker(TrackerConfig(robust_loss=loss), trajectories)
            last = stream[-1]
            spot = last.spots[0]
            changed = Spot(spot.pixel_px, spot.sigma_px, spot.range_m * factor, spot.sigma_range_m)
            tracker.update(last.camera_id, last.timestamp_ns + 40_000_000, [changed])
            after.append(tracker.estimates()[0].position_m)
        pull[loss] = np.linalg.norm(after[1] - after[0])
    assert pull["linear"] > 0
    assert pull["huber"] < 0.8 * pull["linear"]
    assert pull["cauchy"] < pull["huber"]


def test_the_height_prior_holds_a_single_camera_track_near_its_height():
    trajectories = {"r1": circle((3.0, 2.5), 1.0, 12.0, 0.3)}
    one = CAMERAS[:1]
    errors = {}
    for prior in (None, lambda ids: np.full(len(ids), 0.3)):
        # Vertical process noise as loose as horizontally: without the prior the height of a
        # track one camera sees drifts (the room's small vertical noise holds it by itself).
        config = TrackerConfig(height_prior_sigma_m=0.005, vertical_process_noise_m_s2=None)
        tracker, _ = _settled_tracker(config, trajectories, 6.0, one, height_prior=prior)
        estimate = tracker.estimates()[0]
        errors[prior is None] = np.linalg.norm(
            estimate.position_m - truth(trajectories, "r1", estimate.timestamp_ns)
        )
        if prior is not None:
            assert np.sqrt(estimate.covariance_m2[2, 2]) <= 0.0051
            assert abs(estimate.position_m[2] - 0.3) < 0.01
    assert errors[False] < 0.5 * errors[True]


def _crossing(blend_px):
    """r1 and r2 passing 6 cm apart, every camera's brackets; spots closer than ``blend_px``
    in a camera are reported as one spot midway."""
    trajectories = {
        "r1": line((1.5, 2.53, 0.3), (4.5, 2.53, 0.3), 6.0, depart_s=1.0),
        "r2": line((4.5, 2.47, 0.3), (1.5, 2.47, 0.3), 6.0, depart_s=1.0),
    }
    stream = brackets(
        CAMERAS,
        trajectories,
        duration_s=8.0,
        rng=np.random.default_rng(11),
        noise=NoiseModel(sigma_px=0.1),
        blend_px=blend_px,
    )
    return trajectories, stream


def test_ireds_blending_in_one_camera_do_not_drag_their_tracks():
    # r1 and r2 pass 6 cm apart; where they blend in a camera it reports one spot midway.
    trajectories, stream = _crossing(blend_px=12.0)
    worst = {}
    for resolve_px in (1e-3, 15.0):
        tracker = Tracker(CAMERAS, TrackerConfig(resolve_px=resolve_px))
        errors = []
        for b in stream:
            for e in tracker.update(b.camera_id, b.timestamp_ns, b.spots):
                if e.timestamp_ns * 1e-9 - START_S < 1.0:
                    continue
                errors.append(
                    min(
                        np.linalg.norm(e.position_m - truth(trajectories, r, e.timestamp_ns))
                        for r in trajectories
                    )
                )
        worst[resolve_px] = max(errors)
    assert worst[1e-3] > 0.01  # the blended spots drag the tracks where nothing guards them
    assert worst[15.0] < 0.5 * worst[1e-3]


def test_scalar_and_array_association_agree(monkeypatch):
    """Few tracks and spots are associated in plain floats, many with arrays: the same."""
    import space.fusion.tracker as tracker_module

    trajectories = {
        "r1": line((1.5, 2.53, 0.3), (4.5, 2.53, 0.3), 4.0, depart_s=0.5),
        "r2": line((4.5, 2.47, 0.3), (1.5, 2.47, 0.3), 4.0, depart_s=0.5),
        "r3": circle((3.0, 2.5), 1.5, 9.0, 0.35),
    }
    stream = brackets(
        CAMERAS, trajectories, duration_s=5.0, rng=np.random.default_rng(17), blend_px=12.0
    )
    outputs = []
    for limit in (0, 10_000):
        monkeypatch.setattr(tracker_module, "_SCALAR_MAX_PAIRS", limit)
        tracker = Tracker(CAMERAS, TrackerConfig(robust_loss="huber", robust_loss_scale=1.0))
        outputs.append(
            [
                (e.track_id, e.timestamp_ns, e.position_m)
                for b in stream
                for e in tracker.update(b.camera_id, b.timestamp_ns, b.spots)
            ]
        )
    array, scalar = outputs
    assert len(array) == len(scalar) > 100
    assert [a[:2] for a in array] == [s[:2] for s in scalar]
    np.testing.assert_allclose([a[2] for a in array], [s[2] for s in scalar], atol=1e-9)


def test_two_spots_a_camera_found_apart_update_their_tracks_as_resolved():
    # Blobs only below 8 px: from 8 px up the cameras report both spots, closer than the
    # tracker's resolve_px (15 px) to each other.
    trajectories, stream = _crossing(blend_px=8.0)
    seen, worst = {}, {}
    for separated_px in (8.0, 1e9):  # 1e9: never taken as seen apart
        tracker = Tracker(CAMERAS, TrackerConfig(separated_px=separated_px))
        seen[separated_px], errors = 0, []
        for b in stream:
            for e in tracker.update(b.camera_id, b.timestamp_ns, b.spots):
                if e.timestamp_ns * 1e-9 - START_S > 1.0:
                    errors.append(
                        min(
                            np.linalg.norm(e.position_m - truth(trajectories, r, e.timestamp_ns))
                            for r in trajectories
                        )
                    )
            seen[separated_px] += len(tracker.last_association.seen)
        worst[separated_px] = max(errors)
    assert seen[8.0] > seen[1e9]  # the brackets with both spots count as seeing both tracks
    assert worst[8.0] <= worst[1e9]


def test_a_position_names_only_the_cameras_whose_resolved_spots_updated_it_lately():
    window_ns = round(TrackerConfig().camera_window_s * 1e9)
    # One robot, four cameras, then cam0 alone: its positions soon name cam0 only.
    trajectories = {"r1": circle((3.0, 2.5), 1.0, 12.0, 0.3)}
    stream = brackets(CAMERAS, trajectories, duration_s=3.0, rng=np.random.default_rng(5))
    tracker = Tracker(CAMERAS)
    named = []
    for b in stream:
        if b.timestamp_ns * 1e-9 - START_S > 2.0 and b.camera_id != CAMERAS[0].id:
            continue
        named += [
            (b.timestamp_ns, e.cameras)
            for e in tracker.update(b.camera_id, b.timestamp_ns, b.spots)
        ]
    switch_ns = round((START_S + 2.0) * 1e9)
    assert all(len(c) == 4 for t, c in named if t < switch_ns and t > switch_ns - 10**9)
    assert all(c == (CAMERAS[0].id,) for t, c in named if t > switch_ns + window_ns)
    # Two crossing robots whose spots blend: a camera is named only while it has measured the
    # robot's own spot (not a blob of both) within the window.
    blend_px = 12.0
    trajectories, stream = _crossing(blend_px)
    models = {c.id: c for c in CAMERAS}
    tracker = Tracker(CAMERAS)
    clean: dict[tuple[str, str], list[int]] = {}
    fewer = 0
    for b in stream:
        pixels = {
            r: models[b.camera_id].project(
                trajectories[r](np.array([b.timestamp_ns * 1e-9 - START_S]))
            )[0][0]
            for r in trajectories
        }
        blended = np.linalg.norm(pixels["r1"] - pixels["r2"]) < blend_px
        for robot in b.truth_robot:
            if not blended:
                clean.setdefault((b.camera_id, robot), []).append(b.timestamp_ns)
        for e in tracker.update(b.camera_id, b.timestamp_ns, b.spots):
            robot = min(
                trajectories,
                key=lambda r: np.linalg.norm(e.position_m - truth(trajectories, r, e.timestamp_ns)),
            )
            for camera in e.cameras:
                times = clean.get((camera, robot), [])
                assert times and e.timestamp_ns - times[-1] <= window_ns, (camera, robot)
            fewer += len(e.cameras) < 4
    assert fewer  # the blends left some positions with fewer cameras
