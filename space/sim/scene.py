"""What a simulated camera takes and gives: emitters in, frames with their ground truth out.

Both renderers (``space.sim.camera`` and ``space.sim.alt``) take and return these types and
share nothing else, so anything that consumes their frames can be run on either.

Ground truth (``SimFrame.truth``, ``true_integration_s``, ``raw_dn``) is for tests and for
"true parameters" modes only: the estimator must learn everything from captures.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from space.errors import ConfigError


def vector3(value: object, what: str) -> np.ndarray:
    """A read-only finite float64 (3,) array from ``value``; ConfigError otherwise."""
    array = np.array(value, dtype=np.float64).reshape(-1)
    if array.shape != (3,) or not np.all(np.isfinite(array)):
        raise ConfigError(f"{what}: expected 3 finite numbers, got {value!r}")
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class Emitter:
    """One IRED in the world frame (Z up, metres).

    ``position_m``: (3,) m. ``axis``: (3,) direction the IRED points (normalised here).
    ``current_ma``: drive current. ``on``: whether it emits in this frame. ``drift_seed``: the
    unit's identity for its slow thermal drift, so every camera sees the same drift.
    """

    position_m: np.ndarray
    axis: np.ndarray = (0.0, 0.0, 1.0)  # type: ignore[assignment]
    current_ma: float = 5.0
    on: bool = True
    drift_seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "position_m", vector3(self.position_m, "emitter position_m"))
        axis = vector3(self.axis, "emitter axis")
        norm = float(np.linalg.norm(axis))
        if norm < 1e-9:
            raise ConfigError(f"emitter axis: {tuple(axis)} has no direction")
        axis = axis / norm
        axis.setflags(write=False)
        object.__setattr__(self, "axis", axis)
        current = float(self.current_ma)
        if not np.isfinite(current) or current < 0:
            raise ConfigError(f"emitter current_ma: {self.current_ma!r} is not a current >= 0")
        object.__setattr__(self, "current_ma", current)


@dataclass(frozen=True, eq=False)
class EmitterTruth:
    """Ground truth of one emitter in one frame (tests only).

    ``pixel_px``: (2,) distorted image position (u, v) of the spot centre, NaN when behind the
    camera or outside the lens's field. ``in_image``: the centre falls on the sensor.
    ``distance_m``: emitter to the camera centre (entrance pupil). ``depth_m``: along the
    optical axis. ``theta_c_rad``: off-axis angle of the ray at the camera. ``theta_e_rad``:
    angle between the emitter's axis and the direction to the camera.
    ``intensity_w_sr``: on-axis radiant intensity at this current and junction temperature.
    ``flux_w``: radiant flux entering the aperture, ``I(θe)·A·cos θc / d²``.
    ``falloff``: off-axis transmission relative to the optical axis (includes cos θc).
    ``electrons``: expected photo-electrons of the spot in this frame (before noise).
    ``blur_diameter_px``: defocus blur circle. ``sigma_px``: Gaussian part of the spot (lens
    aberrations, diffraction, the source's geometric image).
    """

    pixel_px: np.ndarray
    in_image: bool
    on: bool
    distance_m: float
    depth_m: float
    theta_c_rad: float
    theta_e_rad: float
    junction_temp_c: float
    intensity_w_sr: float
    flux_w: float
    falloff: float
    electrons: float
    blur_diameter_px: float
    sigma_px: float


@dataclass(frozen=True, eq=False)
class SimFrame:
    """One captured frame.

    ``image``: (H, W) uint8 or uint16 grey levels as the camera outputs them.
    ``exposure_s``: the exposure the camera applied and reports (the command rounded to its
    exposure step). ``timestamp_ns``: mid-exposure capture time as given to ``capture``.
    Truth (tests only): ``truth`` one :class:`EmitterTruth` per emitter passed, in order;
    ``true_integration_s`` the effective integration time; ``background_e`` mean dark plus
    ambient electrons per pixel; ``raw_dn`` (H, W) ADC codes before the response curve
    (full-frame captures only, else None).
    """

    image: np.ndarray
    exposure_s: float
    timestamp_ns: int
    camera_id: str
    truth: tuple[EmitterTruth, ...]
    true_integration_s: float
    background_e: float
    raw_dn: np.ndarray | None = None


def check_exposure(exposure_s: float) -> float:
    """``exposure_s`` as a positive finite float; ConfigError otherwise."""
    value = float(exposure_s)
    if not np.isfinite(value) or value <= 0:
        raise ConfigError(f"capture: exposure_s must be a positive time, got {exposure_s!r}")
    return value


def check_emitters(emitters: object) -> list[Emitter]:
    """The emitters of a capture as a list; ConfigError for anything that is not an Emitter."""
    items = list(emitters)  # type: ignore[call-overload]
    for index, emitter in enumerate(items):
        if not isinstance(emitter, Emitter):
            raise ConfigError(f"capture: emitter {index} is a {type(emitter).__name__}")
    return items


def check_ambient(ambient_scale: float) -> float:
    """``ambient_scale`` as a finite float >= 0; ConfigError otherwise."""
    scale = float(ambient_scale)
    if not np.isfinite(scale) or scale < 0:
        raise ConfigError(f"capture: ambient_scale must be >= 0, got {ambient_scale!r}")
    return scale


def check_scene(signal_e_per_s: object, shape: tuple[int, int]) -> np.ndarray:
    """A scene's (H, W) electron rate as float64, matching the sensor ``shape``."""
    signal = np.asarray(signal_e_per_s, dtype=np.float64)
    if signal.shape != shape:
        raise ConfigError(f"capture_scene: signal is {signal.shape}, the sensor is {shape}")
    if not np.all(np.isfinite(signal)) or signal.min() < 0:
        raise ConfigError("capture_scene: signal_e_per_s must be finite and >= 0")
    return signal


def check_pose(R_world_from_cam: object, t_world_from_cam: object) -> tuple[np.ndarray, ...]:
    """Validated (R (3, 3) rotation, t (3,)) camera pose; ConfigError otherwise."""
    R = np.array(R_world_from_cam, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ConfigError(f"camera pose: R_world_from_cam must be (3, 3), got {R.shape}")
    if np.max(np.abs(R.T @ R - np.eye(3))) > 1e-6 or np.linalg.det(R) <= 0:
        raise ConfigError("camera pose: R_world_from_cam is not a rotation")
    t = vector3(t_world_from_cam, "camera pose t_world_from_cam")
    R.setflags(write=False)
    return R, t
