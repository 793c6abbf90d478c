"""Synthetic camera observations of IREDs on known 3D trajectories, for tests and benches.

No images: each robot's IRED position is projected through a ``CameraModel`` and perturbed
with Gaussian pixel noise; ranges follow the on-axis-equivalent range model with a relative
Gaussian error; IREDs blink with their identity codes. It exercises geometry, association and
identity against known truth; the radiometric chain itself is tested on rendered images
elsewhere.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from space.config import FusionParams
from space.fusion.range_model import predict_range
from space.fusion.solver import PointObservation
from space.fusion.tracker import Spot
from space.geometry import CameraModel, Intrinsics, Pose

Trajectory = Callable[[np.ndarray], np.ndarray]
"""times (N,) s -> IRED positions (N, 3) m."""


def room_cameras(
    size_m: tuple[float, float, float] = (6.0, 5.0, 3.0),
    *,
    mount_height_m: float = 2.8,
    inset_m: float = 0.2,
    focal_px: float = 900.0,
    width: int = 1280,
    height: int = 1024,
) -> tuple[CameraModel, ...]:
    """Four cameras high in the room's corners looking at the floor's centre (ids cam-a..d),
    each with a slightly different focal length and lens distortion."""
    x, y, _ = size_m
    corners = [
        (inset_m, inset_m),
        (x - inset_m, inset_m),
        (x - inset_m, y - inset_m),
        (inset_m, y - inset_m),
    ]
    target = (x / 2, y / 2, 0.0)
    cameras = []
    for i, (cx, cy) in enumerate(corners):
        intrinsics = Intrinsics(
            fx=focal_px * (1 + 0.01 * i),
            fy=focal_px * (1 + 0.01 * i) * 1.001,
            cx=width / 2 + 3.0 * i - 4.0,
            cy=height / 2 - 2.0 * i + 1.5,
            distortion=np.array([-0.12 + 0.015 * i, 0.05, 4e-4, -3e-4, -0.01]),
            width=width,
            height=height,
        )
        pose = Pose.look_at((cx, cy, mount_height_m), target)
        cameras.append(CameraModel(f"cam-{'abcd'[i]}", intrinsics, pose))
    return tuple(cameras)


@dataclass(frozen=True)
class NoiseModel:
    """Measurement noise of the synthetic cameras.

    ``sigma_px`` per-axis centroid noise; ``range_sigma_fraction`` relative range noise (also
    reported as the range's σ); ``miss_probability`` chance that a lit, visible spot is not
    reported; ``emitter_pattern``/``emitter_axis`` the IRED's P(θe) and axis (None: default).
    """

    sigma_px: float = 0.1
    range_sigma_fraction: float = 0.01
    miss_probability: float = 0.0
    emitter_pattern: Callable[[np.ndarray], np.ndarray] | None = None
    emitter_axis: tuple[float, float, float] = (0.0, 0.0, 1.0)


def _measure(
    camera: CameraModel, points_m: np.ndarray, rng: np.random.Generator, noise: NoiseModel
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Noisy pixels (N, 2), noisy ranges (N,) and visibility (N,) of ``points_m`` (N, 3)."""
    pixels, visible = camera.project(points_m)
    axis = np.asarray(noise.emitter_axis, dtype=np.float64)
    ranges, _ = predict_range(points_m, camera.centre_m, axis, noise.emitter_pattern)
    # The IRED must face the camera (θe < 90°) to be seen at all.
    facing = (camera.centre_m - points_m) @ axis > 0
    pixels = pixels + rng.normal(0.0, noise.sigma_px, pixels.shape)
    ranges = ranges * (1.0 + rng.normal(0.0, noise.range_sigma_fraction, ranges.shape))
    return pixels, ranges, visible & facing


def observe_point(
    cameras: Sequence[CameraModel],
    point_m: np.ndarray,
    rng: np.random.Generator,
    noise: NoiseModel = NoiseModel(),
    *,
    with_range: bool = True,
) -> list[PointObservation]:
    """One noisy ``PointObservation`` per camera that sees ``point_m`` (3,)."""
    out = []
    for camera in cameras:
        pixels, ranges, visible = _measure(camera, np.asarray(point_m)[None, :], rng, noise)
        if visible[0]:
            sigma_range = noise.range_sigma_fraction * ranges[0] if with_range else None
            out.append(
                PointObservation(
                    camera,
                    pixels[0],
                    noise.sigma_px,
                    ranges[0] if with_range else None,
                    sigma_range,
                )
            )
    return out


def circle(
    centre_m: tuple[float, float],
    radius_m: float,
    period_s: float,
    height_m: float,
    phase_rad: float = 0.0,
) -> Trajectory:
    """A robot driving round a circle at constant speed, IRED at ``height_m``."""

    def position(times_s: np.ndarray) -> np.ndarray:
        angle = phase_rad + 2 * np.pi * np.asarray(times_s) / period_s
        return np.column_stack(
            [
                centre_m[0] + radius_m * np.cos(angle),
                centre_m[1] + radius_m * np.sin(angle),
                np.full(angle.shape, height_m),
            ]
        )

    return position


def line(
    start_m: Sequence[float],
    end_m: Sequence[float],
    duration_s: float,
    depart_s: float = 0.0,
    *,
    smooth: bool = True,
) -> Trajectory:
    """A robot waiting at ``start_m`` until ``depart_s``, driving to ``end_m`` in
    ``duration_s``, then standing still. ``smooth``: a cosine speed profile (finite
    acceleration, like a real drive); otherwise constant speed with instant start and stop."""
    start, end = np.asarray(start_m, dtype=np.float64), np.asarray(end_m, dtype=np.float64)

    def position(times_s: np.ndarray) -> np.ndarray:
        fraction = np.clip((np.asarray(times_s) - depart_s) / duration_s, 0.0, 1.0)
        if smooth:
            fraction = 0.5 * (1.0 - np.cos(np.pi * fraction))
        return start + fraction[:, None] * (end - start)

    return position


@dataclass(frozen=True)
class Bracket:
    """One camera's report for one exposure bracket, with the truth behind each spot.

    ``truth_robot`` names the robot each spot came from and ``truth_m`` (3,) per spot its true
    position: for scoring only, never given to the estimator.
    """

    camera_id: str
    timestamp_ns: int
    spots: tuple[Spot, ...]
    truth_robot: tuple[str, ...]
    truth_m: tuple[np.ndarray, ...]


def lit(code: str, time_s: np.ndarray, cycle_s: float) -> np.ndarray:
    """Whether an IRED with identity ``code`` is on at ``time_s`` (bit k over [kT, (k+1)T))."""
    bits = np.array([c == "1" for c in code])
    return bits[np.floor(np.asarray(time_s) / cycle_s).astype(np.int64) % len(code)]


def brackets(
    cameras: Sequence[CameraModel],
    trajectories: Mapping[str, Trajectory],
    *,
    duration_s: float,
    rng: np.random.Generator,
    noise: NoiseModel = NoiseModel(),
    rate_hz: float = 25.0,
    codes: Mapping[str, str] | None = None,
    cycle_s: float = FusionParams.identity_cycle_ns / 1e9,
    bracket_s: float = 0.032,
    start_s: float = 1000.0,
    merge_px: float = 4.0,
    blend_px: float = 0.0,
    crowd_px: float = 0.0,
    crowd_pull_px: float = 0.0,
) -> list[Bracket]:
    """Every camera's brackets over ``duration_s``, in capture-time order.

    Cameras run at ``rate_hz`` with their own random phase and a little jitter (not
    synchronised). Trajectories take time from ``start_s`` (the shared clock, s). An IRED is on
    per its code at mid-bracket; brackets within ``bracket_s / 2`` of a code-slot boundary see
    it on or off at random (the frames straddle the switch). Spots of two robots closer than
    ``merge_px`` in a camera are both dropped (they would blend into one blob); those closer
    than ``blend_px`` (if larger) are reported as one spot midway, as a blob of two IREDs
    measures; those closer than ``crowd_px`` (if larger) are flagged ``crowded`` and each is
    pulled toward the other by ``crowd_pull_px`` × (1 − gap / ``crowd_px``), as a centroid
    window cut at the midline still takes some of the neighbour's light. ``cycle_s``: the
    codes' slot length, by default the room's
    (``identity_cycle_ns``), which the identity decoder also takes by default.
    """
    out = []
    for camera in cameras:
        phase = rng.uniform(0.0, 1.0 / rate_hz)
        count = int(duration_s * rate_hz)
        times = start_s + phase + np.arange(count) / rate_hz + rng.normal(0, 2e-4, count)
        names = list(trajectories)
        positions = np.stack([trajectories[name](times - start_s) for name in names], axis=1)
        for k, time_s in enumerate(times):
            points = positions[k]
            pixels, ranges, visible = _measure(camera, points, rng, noise)
            on = np.ones(len(names), dtype=bool)
            if codes is not None:
                on = np.array([bool(lit(codes[name], time_s, cycle_s)) for name in names])
                to_edge = abs(time_s / cycle_s - round(time_s / cycle_s)) * cycle_s
                if to_edge < bracket_s / 2:
                    on &= rng.random(len(names)) < 0.5
            keep = visible & on & (rng.random(len(names)) >= noise.miss_probability)
            pixels = pixels.copy()
            crowded = np.zeros(len(names), dtype=bool)
            for i, j in np.argwhere(np.triu(np.ones((len(names),) * 2, dtype=bool), 1)):
                if visible[i] and visible[j]:
                    offset = pixels[j] - pixels[i]
                    gap = np.linalg.norm(offset)
                    if gap < merge_px:
                        keep[i] = keep[j] = False
                    elif gap < blend_px and keep[i] and keep[j]:
                        pixels[i] = 0.5 * (pixels[i] + pixels[j])
                        keep[j] = False
                    elif gap < crowd_px and keep[i] and keep[j]:
                        pull = crowd_pull_px * (1.0 - gap / crowd_px) * offset / gap
                        pixels[i] += pull
                        pixels[j] -= pull
                        crowded[i] = crowded[j] = True
            order = rng.permutation(np.nonzero(keep)[0])
            spots = tuple(
                Spot(
                    pixels[i],
                    noise.sigma_px,
                    float(ranges[i]),
                    noise.range_sigma_fraction * float(ranges[i]),
                    ("crowded",) if crowded[i] else (),
                )
                for i in order
            )
            out.append(
                Bracket(
                    camera.id,
                    round(time_s * 1e9),
                    spots,
                    tuple(names[i] for i in order),
                    tuple(points[i] for i in order),
                )
            )
    out.sort(key=lambda b: b.timestamp_ns)
    return out
