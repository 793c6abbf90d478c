"""One camera's per-bracket step (pure): the frames of a bracket -> a ``space.observation/1``.

:class:`CameraStep` holds what a camera node knows from its calibration file (response, the
differential model, off-axis falloff, intrinsics and extrinsics) and its bracket. Per bracket
it calls :func:`space.spots.measure_bracket` (centroids for the bracket's timestamp), then
for every spot: the pixel σ (the centroid's combined with the calibration's reprojection
RMS, since a pixel is only as good as the model that makes it a ray), the unit ray in the room
frame and θc from the calibrated camera model, V(θc) from the calibrated falloff, and the
distance of eq. 5 with ``gain = V(θc)``. The emitter angle θe is unknown here (it needs the
IRED's position), so the distance is the on-axis-equivalent range ``d / sqrt(P(θe))`` that
the fusion refines. No estimate (no usable slope, a non-positive denominator, θc outside the
falloff calibration) is ``null`` with a flag, never NaN.

Background: E_r is measured as the calibration measured it (``[radiometric]
subtract_background``). When the background is removed, ambient IR that changed since
calibration does not matter; when it is kept (the k's then hold the calibration's ambient),
a spot whose background grows with exposure unlike at calibration is flagged
``background_changed``.

Drive current: the camera cannot tell robots apart, so every spot is measured with one
assumed current, which each spot reports (:func:`assumed_current_ma` picks it). In a room whose
robots use current-level identity codes (``identity_levels_ma``) each spot also carries its
range at every level (``levels``) and the slope's σ, and the fusion decides which level the
IRED had; each observation says how long its bracket lasted (``span_ns``), so the fusion knows
whether a level switch fell inside it.

Exposure adaptation: when a spot saturates or every spot is too dim, ``measure_bracket``
suggests other t_n; the step uses them from the next bracket on, and each observation
reports the exposures it used and whether they differ from the configured ones
(``adapted``). A bracket without any spot goes back to the configured t_n.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from space.bracket import AMBIENT_SIGMAS
from space.calibfile import CameraCalibration, read_calibration
from space.config import BracketConfig, RobotConfig, RoomConfig
from space.errors import CalibrationError
from space.frames import same_exposure
from space.geometry import CameraModel
from space.levels import check_levels, room_levels_ma
from space.messages import LevelRange, Observation, Spot
from space.offaxis import Falloff
from space.radiometry import DifferentialModel
from space.response import InverseResponse
from space.spots import (
    NO_DISTANCE_FLAGS,
    BracketError,
    BracketSpots,
    MeasuredSpot,
    SpotSettings,
    measure_bracket,
)

# Flags this step adds to those of space.spots.FLAGS.
OUTSIDE_FALLOFF = "outside_falloff"  # θc beyond the falloff calibration's range: no distance
NO_ESTIMATE = "no_estimate"
BACKGROUND_CHANGED = "background_changed"  # ambient unlike at calibration (background kept)
NO_CENTROID = "no_centroid"  # no light above the window's noise: σ is the window's half-size
REFERENCE_TOLERANCE = 0.1  # bracket and calibration t_r must agree this well (relative)


def assumed_current_ma(robots: Sequence[RobotConfig]) -> tuple[float, str]:
    """The drive current a camera assumes for every spot, and a note when robots differ.

    All robots at one current: that current and ``""``. Otherwise the most common current
    (the lowest among equally common ones) and a one-line note naming the robots it is wrong
    for. No robots: 5 mA (the paper's) and a note.
    """
    if not robots:
        return 5.0, "no robots configured: assuming 5 mA"
    counts = Counter(r.current_ma for r in robots)
    best = max(counts.values())
    current = min(c for c, n in counts.items() if n == best)
    others = [f"{r.id} ({r.current_ma:g} mA)" for r in robots if r.current_ma != current]
    if not others:
        return current, ""
    return current, f"robots differ in drive current; assuming {current:g} mA, wrong for " + (
        ", ".join(others)
    )


@dataclass(frozen=True)
class StepSettings:
    """Knobs of the step: at most ``max_spots`` spots per bracket; ``min_signal`` (fraction of
    full scale) and ``spots`` as in :func:`space.spots.measure_bracket`; ``adapt``: follow
    the exposure suggestions (off for sources that replay fixed exposures), rounded to
    multiples of ``exposure_step_s`` (V4L2's unit), so cameras see few distinct settings."""

    max_spots: int = 16
    min_signal: float = 0.03
    spots: SpotSettings = field(default_factory=SpotSettings)
    adapt: bool = True
    exposure_step_s: float = 1e-4


@dataclass(frozen=True, eq=False)
class Measured:
    """Frames measured by :meth:`CameraStep.measure`: the spots as measured, as message spots
    (same order), the instant their pixels are for, and the frames' span (start, length, ns)."""

    bracket: BracketSpots
    spots: tuple[Spot, ...]
    timestamp_ns: int
    start_ns: int
    span_ns: int


@dataclass(frozen=True, eq=False)
class StepResult:
    """One bracket's outcome: the message, the spots as measured (same order as the
    message's), and the bracket (t_r first, then the t_n) the next capture should use."""

    observation: Observation
    bracket: BracketSpots
    next_exposures_s: tuple[float, ...]


def _rms(info: dict) -> float:
    """A calibration section's ``rms_px`` (0 where it has none or it is not a number)."""
    value = info.get("rms_px", 0.0)
    return float(value) if isinstance(value, int | float) and math.isfinite(value) else 0.0


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


class CameraStep:
    """Frames of one bracket -> an :class:`~space.messages.Observation`, for one camera.

    ``calibration``: the camera's calibration (response, radiometric, falloff, intrinsics and
    extrinsics are all needed; ``calibration_path`` names the file in errors). ``bracket``:
    the configured exposures. ``current_ma``: the drive current assumed for every spot.
    ``levels_ma``: the room's current levels (level codes), each spot's range at each.
    """

    def __init__(
        self,
        camera_id: str,
        room_id: str,
        calibration: CameraCalibration,
        bracket: BracketConfig,
        current_ma: float,
        *,
        calibration_path: str = "calibration",
        settings: StepSettings | None = None,
        levels_ma: Sequence[float] = (),
    ) -> None:
        path = calibration_path
        self.camera_id = camera_id
        self.room_id = room_id
        self.response: InverseResponse = calibration.require_response(path)
        self.model: DifferentialModel = calibration.require_radiometric(path)
        self.camera: CameraModel = calibration.camera_model(path, camera_id)
        if calibration.falloff is None:
            raise CalibrationError(f"{path}: no [falloff] section (calibrate the off-axis falloff)")
        self.falloff: Falloff = calibration.falloff
        t_model = self.model.reference_exposure_s
        if abs(bracket.reference_exposure_s - t_model) > REFERENCE_TOLERANCE * t_model:
            raise CalibrationError(
                f"{path}: [radiometric] was calibrated with t_r = {t_model * 1e3:g} ms, the "
                f"bracket uses {bracket.reference_exposure_s * 1e3:g} ms"
            )
        if not (math.isfinite(current_ma) and current_ma > 0):
            raise CalibrationError(f"camera {camera_id}: assumed current {current_ma!r} mA")
        # A pixel is only as good as the model that turns it into a ray: the calibration's
        # reprojection RMS joins each centroid's own σ.
        self.model_sigma_px = math.hypot(
            _rms(calibration.intrinsics_info), _rms(calibration.extrinsics_info)
        )
        self.roi_px = calibration.settings.roi_px
        self.subtract_background = calibration.settings.subtract_background
        self.configured = bracket
        self.current_ma = float(current_ma)
        self.levels_ma = tuple(float(level) for level in levels_ma)
        self.settings = settings or StepSettings()
        self.sequence = 0
        self._exposures_s: tuple[float, ...] = tuple(bracket.exposures_s)

    @property
    def exposures_s(self) -> tuple[float, ...]:
        """The bracket to capture next: t_r, then the t_n in use."""
        return (self.configured.reference_exposure_s, *self._exposures_s)

    @property
    def adapted(self) -> bool:
        """Whether the t_n in use differ from the configured ones."""
        return not all(
            same_exposure(a, b)
            for a, b in zip(self._exposures_s, self.configured.exposures_s, strict=True)
        )

    def _on_grid(self, exposures_s: Sequence[float]) -> tuple[float, ...]:
        """t_n rounded to the exposure grid, each at least one step above t_r and above the
        one before it."""
        step = self.settings.exposure_step_s
        out: list[float] = []
        floor = self.configured.reference_exposure_s
        for t in exposures_s:
            value = max(round(t / step) * step, floor + step)
            out.append(round(value, 9))
            floor = value
        return tuple(out)

    def _check_size(self, frames: Sequence[np.ndarray]) -> None:
        k = self.camera.intrinsics
        for index, frame in enumerate(frames):
            shape = getattr(frame, "shape", None)
            if shape is None or len(shape) != 2 or (shape[1], shape[0]) != (k.width, k.height):
                got = f"{shape[1]}x{shape[0]} px" if shape and len(shape) == 2 else f"{shape}"
                raise BracketError(
                    f"camera {self.camera_id}: bracket frame {index} is {got}, the calibration "
                    f"is for {k.width}x{k.height} px grey frames"
                )

    def _background_changed(self, spot: MeasuredSpot) -> bool:
        """Whether the ROI background grows with exposure unlike at calibration; only
        matters when it is not removed (the k's then hold the calibration's background)."""
        model = self.model
        if self.subtract_background or model.border_slope_sigma <= 0:
            return False
        if not (math.isfinite(spot.border_slope) and math.isfinite(spot.sigma_border_slope)):
            return False
        limit = AMBIENT_SIGMAS * math.hypot(spot.sigma_border_slope, model.border_slope_sigma)
        return abs(spot.border_slope - model.border_slope_per_s) > limit

    def _spot(
        self,
        spot: MeasuredSpot,
        ray: np.ndarray,
        theta_c: float,
        ranges: Sequence[tuple[float, float] | tuple[None, None]],
    ) -> Spot:
        """The message spot; ``ranges``: (distance, σ) at the assumed current, then at each
        level (:meth:`_ranges`)."""
        flags = list(spot.flags)
        if self._background_changed(spot):
            flags.append(BACKGROUND_CHANGED)
        sigma_px = math.hypot(spot.sigma_px, self.model_sigma_px)
        if not math.isfinite(sigma_px):
            r0, r1, c0, c1 = spot.box
            sigma_px = 0.5 * max(r1 - r0, c1 - c0)
            flags.append(NO_CENTROID)
        if theta_c > self.falloff.max_theta_rad:
            flags.append(OUTSIDE_FALLOFF)
        distance, sigma = ranges[0]
        if distance is None:
            flags.append(NO_ESTIMATE)
        levels = tuple(
            LevelRange(level, *pair) for level, pair in zip(self.levels_ma, ranges[1:], strict=True)
        )
        return Spot(
            u_px=spot.u_px,
            v_px=spot.v_px,
            sigma_px=sigma_px,
            ray_world=tuple(float(x) for x in ray),
            theta_c_rad=theta_c,
            slope=spot.slope if math.isfinite(spot.slope) else 0.0,
            slope_residual=spot.slope_residual if math.isfinite(spot.slope_residual) else 0.0,
            distance_m=distance,
            sigma_m=sigma,
            current_ma=self.current_ma,
            flags=tuple(dict.fromkeys(flags)),
            sigma_slope=_finite(spot.sigma_slope) if self.levels_ma else None,
            levels=levels,
            model_sigma_px=self.model_sigma_px,
        )

    def _ranges(
        self, spots: Sequence[MeasuredSpot], thetas: np.ndarray
    ) -> list[list[tuple[float, float] | tuple[None, None]]]:
        """Eq. 5 for every spot (at its off-axis angle ``thetas`` (S,), rad) at the assumed
        current and then at each level, in one evaluation: per spot, (distance m, σ m) or
        (None, None) without an estimate (no usable slope, θc beyond the falloff)."""
        currents = np.array([self.current_ma, *self.levels_ma])
        inside = thetas <= self.falloff.max_theta_rad
        gain = np.zeros(len(spots))
        if inside.any():
            gain[inside] = self.falloff(thetas[inside])
        usable = np.array(
            [
                math.isfinite(s.slope) and not any(f in s.flags for f in NO_DISTANCE_FLAGS)
                for s in spots
            ]
        )
        slope = np.array([s.slope if u else 0.0 for s, u in zip(spots, usable, strict=True)])
        sigma_slope = np.array(
            [s.sigma_slope if u else 0.0 for s, u in zip(spots, usable, strict=True)]
        )
        estimate = self.model.distance_from_slope(
            slope[:, None], currents[None, :], sigma_slope=sigma_slope[:, None], gain=gain[:, None]
        )
        ok = (
            estimate.valid
            & (usable & (gain > 0))[:, None]
            & np.isfinite(estimate.distance_m)
            & np.isfinite(estimate.sigma_m)
        )
        out = []
        for row_ok, row_d, row_s in zip(
            ok.tolist(), estimate.distance_m.tolist(), estimate.sigma_m.tolist(), strict=True
        ):
            pairs = zip(row_ok, row_d, row_s, strict=True)
            out.append([(d, s) if good else (None, None) for good, d, s in pairs])
        return out

    def measure(
        self,
        frames: Sequence[np.ndarray],
        exposures_s: Sequence[float],
        timestamps_ns: Sequence[int],
        at_ns: int | None = None,
    ) -> Measured:
        """Spots of ``frames`` (M, each (H, W) uint8/uint16, one a reference), with the
        exposures actually applied (s) and their mid-exposure timestamps (ns), their pixels
        for the instant ``at_ns`` (None: the middle of the frames' span). No state changes.
        Raises BracketError for frames of the wrong size or type, or no reference frame."""
        self._check_size(frames)
        if len(timestamps_ns) != len(frames):
            raise BracketError(
                f"camera {self.camera_id}: {len(timestamps_ns)} timestamps for {len(frames)} frames"
            )
        t = np.asarray(exposures_s, dtype=np.float64)
        start = min(ts - round(e * 5e8) for ts, e in zip(timestamps_ns, t, strict=True))
        end = max(ts + round(e * 5e8) for ts, e in zip(timestamps_ns, t, strict=True))
        timestamp_ns = max((start + end) // 2, 0) if at_ns is None else int(at_ns)
        found = measure_bracket(
            frames,
            t,
            self.response,
            reference_exposure_s=self.configured.reference_exposure_s,
            roi_px=self.roi_px,
            max_spots=self.settings.max_spots,
            min_signal=self.settings.min_signal,
            subtract_background=self.subtract_background,
            settings=self.settings.spots,
            frame_times_s=[(ts - timestamp_ns) * 1e-9 for ts in timestamps_ns],
        )
        spots: tuple[Spot, ...] = ()
        if found.spots:
            pixels = np.array([[s.u_px, s.v_px] for s in found.spots])
            spots = self.spots_at(found.spots, pixels)
        return Measured(found, spots, timestamp_ns, max(start, 0), max(end - start, 0))

    def spots_at(self, measured: Sequence[MeasuredSpot], pixels: np.ndarray) -> tuple[Spot, ...]:
        """The message spots of ``measured`` at ``pixels`` (S, 2): rays, θc, σ, distances."""
        rays, thetas = self.camera.rays_and_off_axis(pixels)
        ranges = self._ranges(measured, thetas)
        return tuple(
            self._spot(s, ray, float(th), r)
            for s, ray, th, r in zip(measured, rays, thetas, ranges, strict=True)
        )

    def process(
        self,
        frames: Sequence[np.ndarray],
        exposures_s: Sequence[float],
        timestamps_ns: Sequence[int],
    ) -> StepResult:
        """One bracket: ``frames`` (M, each (H, W) uint8/uint16) with the exposures actually
        applied (s) and their mid-exposure timestamps (ns). Raises BracketError for frames of
        the wrong size or type, or a bracket without its reference frame."""
        measured = self.measure(frames, exposures_s, timestamps_ns)
        return self.finish(measured.bracket, self.observation_of(measured))

    def observation_of(self, measured: Measured) -> Observation:
        """The bracket message of a bracket's measured frames."""
        found = measured.bracket
        t = found.exposures_s
        return Observation(
            room=self.room_id,
            camera=self.camera_id,
            sequence=self.sequence,
            timestamp_ns=measured.timestamp_ns,
            reference_exposure_s=float(t[found.reference_index]),
            exposures_s=tuple(float(x) for x in np.delete(t, found.reference_index)),
            adapted=self.adapted,
            spots=measured.spots,
            span_ns=measured.span_ns,
        )

    def finish(self, found: BracketSpots, observation: Observation) -> StepResult:
        """End a bracket whose spots are ``found`` and whose message is ``observation``: the
        sequence moves on and the exposures follow the bracket's suggestion."""
        self.sequence += 1
        if self.settings.adapt:
            if not found.spots:
                self._exposures_s = tuple(self.configured.exposures_s)
            elif found.suggestion:
                suggested = list(found.suggested_exposures_s)
                del suggested[found.reference_index]
                self._exposures_s = self._on_grid(suggested)
        return StepResult(observation, found, self.exposures_s)


def make_step(room: RoomConfig, camera_id: str, *, adapt: bool = True) -> CameraStep:
    """The camera's step from its calibration file and the room's robots (CalibrationError
    naming the file when a section is missing)."""
    camera = room.camera(camera_id)
    calibration = read_calibration(camera.calibration)
    check_levels(room, [(camera_id, str(camera.calibration), calibration)])
    current_ma, note = assumed_current_ma(room.robots)
    if note:
        logging.getLogger("space.camera").warning("camera %s: %s", camera_id, note)
    return CameraStep(
        camera_id,
        room.room,
        calibration,
        camera.bracket,
        current_ma,
        calibration_path=str(camera.calibration),
        settings=StepSettings(adapt=adapt),
        levels_ma=room_levels_ma(room.robots) or (),
    )
