"""Simulated capture sessions written as frame folders (design §6), so simulated and real
captures take one path into calibration and measurement.

- :func:`render_response_stack`: an exposure stack of a static IR-lit target (a log gradient
  across the frame in stepped bands, with an unlit patch), full frames.
- :func:`render_distance_series`: the paper's bench, camera and IRED aligned on the optical
  axis; one bracket per (distance, current, repeat), one frame per exposure, fast-path frames
  (full model in a window of at least 145 × 145 px around the spot) unless ``full_frame``.

Timestamps follow a bench's pace: frames of a bracket one after another (exposure plus
readout), a few seconds to change the current, most of a minute to move the IRED. A session
starts at a time drawn from its seed, so sessions see different thermal drift.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from space.errors import ConfigError
from space.frames import FrameFolderWriter
from space.sim.alt import AltSimCamera
from space.sim.camera import SimCamera
from space.sim.scene import Emitter

RENDERERS = ("main", "alt")
CALIBRATION_DISTANCES_M = (2.5, 3.0, 3.5, 4.0)
CALIBRATION_CURRENTS_MA = (3.0, 5.0, 7.0)
CALIBRATION_EXPOSURES_S = tuple(round(k * 1e-3, 6) for k in range(2, 13))
BENCH_HEIGHT_M = 1.0
CURRENT_CHANGE_S = 3.0
DISTANCE_CHANGE_S = 45.0
SESSION_EPOCH_NS = 1_244_800_000 * 10**9  # sessions start within a day of this instant


def make_camera(
    renderer: str,
    profile: str,
    seed: int,
    R_world_from_cam: np.ndarray | None = None,
    t_world_from_cam: np.ndarray | None = None,
    camera_id: str = "cam0",
) -> SimCamera | AltSimCamera:
    """A camera of the named renderer (``main`` or ``alt``) and profile."""
    if renderer == "main":
        cls = SimCamera
    elif renderer == "alt":
        cls = AltSimCamera
    else:
        raise ConfigError(f"renderer {renderer!r} is unknown; choose one of {', '.join(RENDERERS)}")
    return cls(profile, seed, R_world_from_cam, t_world_from_cam, camera_id)


def bench_pose(height_m: float = BENCH_HEIGHT_M) -> tuple[np.ndarray, np.ndarray]:
    """The bench camera: at (0, 0, height) looking along world +X, image x towards −Y.

    Returns ``(R_world_from_cam (3, 3), t_world_from_cam (3,) m)``.
    """
    R = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    return R, np.array([0.0, 0.0, height_m])


def bench_emitter(
    distance_m: float, current_ma: float, height_m: float = BENCH_HEIGHT_M
) -> Emitter:
    """An IRED on the bench camera's optical axis at ``distance_m``, pointing at the camera."""
    return Emitter(
        position_m=(distance_m, 0.0, height_m), axis=(-1.0, 0.0, 0.0), current_ma=current_ma
    )


def stack_target(width_px: int, height_px: int, peak_e_per_s: float) -> np.ndarray:
    """(H, W) photo-electron rate of an IR-lit target: a 3.5-decade log gradient left to
    right in five stepped bands (×1 … ×0.2) top to bottom, and an unlit 64 px patch."""
    cols = np.arange(width_px) / max(width_px - 1, 1)
    gradient = 10.0 ** (-3.5 * cols)
    band = np.minimum(np.arange(height_px) * 5 // height_px, 4)
    steps = np.array([1.0, 0.6, 0.4, 0.28, 0.2])[band]
    target = peak_e_per_s * steps[:, None] * gradient[None, :]
    target[:64, :64] = 0.0
    return target


def _start_ns(seed: int, start_ns: int | None) -> int:
    if start_ns is not None:
        return int(start_ns)
    offset_s = float(np.random.default_rng([seed, 0x57A]).uniform(0.0, 86_400.0))
    return SESSION_EPOCH_NS + int(offset_s * 1e9)


def render_response_stack(
    out_dir: str | Path,
    profile: str = "paper",
    seed: int = 0,
    exposures_s: Sequence[float] | None = None,
    *,
    renderer: str = "main",
    camera_id: str = "cam0",
    start_ns: int | None = None,
) -> Path:
    """An exposure stack (one bracket) of :func:`stack_target` into ``out_dir``.

    ``exposures_s`` default: 15 exposures from 0.25 ms to 32 ms in steps of √2. The target is
    lit so that its brightest part fills the full well in 1 ms. ``current_ma`` is 0 (no IRED).
    """
    exposures = (
        tuple(0.25e-3 * 2 ** (k / 2) for k in range(15)) if exposures_s is None else exposures_s
    )
    cam = make_camera(renderer, profile, seed, camera_id=camera_id)
    height, width = cam.true_intrinsics.height, cam.true_intrinsics.width
    target = stack_target(width, height, cam.full_well_e / 1e-3)
    t_ns = _start_ns(seed, start_ns)
    out = Path(out_dir)
    with FrameFolderWriter(out) as writer:
        for exposure in exposures:
            applied = cam.applied_exposure_s(exposure)
            frame = cam.capture_scene(target, exposure, t_ns + int(applied * 5e8))
            writer.add(
                frame.image,
                camera=camera_id,
                bracket=0,
                timestamp_ns=frame.timestamp_ns,
                exposure_s=frame.exposure_s,
                current_ma=0.0,
            )
            t_ns += int(cam.frame_time_s(exposure) * 1e9)
    return out


def render_distance_series(
    out_dir: str | Path,
    profile: str = "paper",
    seed: int = 0,
    distances_m: Sequence[float] = CALIBRATION_DISTANCES_M,
    currents_ma: Sequence[float] = CALIBRATION_CURRENTS_MA,
    exposures_s: Sequence[float] = CALIBRATION_EXPOSURES_S,
    repeats: int = 1,
    *,
    renderer: str = "main",
    camera_id: str = "cam0",
    full_frame: bool = False,
    start_ns: int | None = None,
) -> Path:
    """The paper's bench into ``out_dir``: brackets over distances × currents × repeats.

    Bracket numbers count from 0 in that order; each bracket holds one frame per exposure in
    the order given; ``distance_m`` is the camera–IRED distance.
    """
    if repeats < 1:
        raise ConfigError(f"render_distance_series: repeats must be >= 1, got {repeats}")
    if not distances_m or not currents_ma or not exposures_s:
        raise ConfigError("render_distance_series: distances, currents and exposures are needed")
    R, t = bench_pose()
    cam = make_camera(renderer, profile, seed, R, t, camera_id)
    t_ns = _start_ns(seed, start_ns)
    out = Path(out_dir)
    bracket = 0
    with FrameFolderWriter(out) as writer:
        for distance in distances_m:
            for current in currents_ma:
                emitter = bench_emitter(float(distance), float(current))
                for _ in range(repeats):
                    for exposure in exposures_s:
                        applied = cam.applied_exposure_s(exposure)
                        frame = cam.capture(
                            [emitter], exposure, t_ns + int(applied * 5e8), full_frame=full_frame
                        )
                        writer.add(
                            frame.image,
                            camera=camera_id,
                            bracket=bracket,
                            timestamp_ns=frame.timestamp_ns,
                            exposure_s=frame.exposure_s,
                            current_ma=float(current),
                            distance_m=float(distance),
                        )
                        t_ns += int(cam.frame_time_s(exposure) * 1e9)
                    bracket += 1
                t_ns += int(CURRENT_CHANGE_S * 1e9)
            t_ns += int(DISTANCE_CHANGE_S * 1e9)
    return out
