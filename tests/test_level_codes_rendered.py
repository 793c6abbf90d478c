"""Current-level identity codes on rendered frames: one camera alone, from the room's start,
binds every robot from the brightness changes between code slots (no second camera ever
fixes a range), and never to another robot's track. The camera step knows only the
calibration files ``room_calibration`` produced from other simulated captures."""

from __future__ import annotations

import numpy as np
import pytest

from space.apps.bench.fusion_rendered import _render_camera
from space.apps.bench.fusion_scoring import robot_truth
from space.fusion.step import FusionStep, camera_models

SECONDS = 3.0  # the codes' period is 1.6 s


@pytest.mark.slow
def test_one_camera_alone_binds_every_robot_from_its_brightness_changes(room_calibration):
    room = room_calibration
    camera = room.cameras[0].id
    # Every camera "live" for 0 s, then each alone for SECONDS: only the first is rendered.
    rendered = _render_camera((str(room.path), camera, 2_000 * 10**9, 0.0, 4 * SECONDS, 0.0))
    # Both pipelines' messages: one per bracket, and one per frame (bearings from every frame,
    # a range from the bracket's last).
    for pipeline in ("bracket", "frame"):
        frames = [timed.frame for timed in rendered[pipeline]]
        assert len(frames) >= 25, pipeline
        bound_at = _bind_from(room, camera, frames)
        assert sorted(bound_at) == sorted(r.id for r in room.robots), pipeline
        assert max(bound_at.values()) < 2 * 1.6, (pipeline, bound_at)


def _bind_from(room, camera: str, frames) -> dict[str, float]:
    """Fuse one camera's messages; when each robot was first bound (s from the first)."""
    step = FusionStep(room, camera_models(room))
    truth_at = robot_truth(room, 0.0)
    start_ns = frames[0].obs.timestamp_ns
    bound_at, positions = {}, 0
    for frame in sorted(frames, key=lambda f: f.obs.timestamp_ns):
        for p in step(frame.obs):
            assert set(p.cameras) <= {camera}
            if not p.identity_bound:
                continue
            positions += 1
            truth = truth_at(p.timestamp_ns)
            distances = {r: float(np.linalg.norm(np.asarray(p.position_m) - x))
                         for r, x in truth.items()}  # fmt: skip
            assert min(distances, key=distances.get) == p.robot, (p.robot, distances)
            bound_at.setdefault(p.robot, (p.timestamp_ns - start_ns) / 1e9)
    print(f"bound at {bound_at} s from {camera} alone; {positions} bound positions")
    return bound_at
