"""One camera's per-frame step (pure): each frame of a bracket -> a per-frame observation.

A bracket (t_r, then the t_n) gives one radiometric distance, but every frame has a spot whose
centroid is a bearing at that frame's own time. :class:`FrameStep` wraps a
:class:`~space.camera_step.CameraStep` and turns each frame, as it is read out, into a
``space.observation/1.2`` with ``frame_index`` set:

- the reference frame: the spots found in it alone (pixel, σ, ray), no radiometry;
- a t_n frame before the last: its spots measured against the latest reference frame of the
  same bracket (``range_frames`` = those two), so each has a distance from that pair;
- the last frame: the bracket's full estimate (every frame, as the bracket step gives it),
  with that frame's pixels; the bracket's own observation comes with it
  (:attr:`FrameOutcome.bracket`, the same as the bracket step's on those frames).

Pixels are always the frame's own centroids. A pixel's σ is the centroid's own (its window's
background noise and its shot noise, which grows as 1/√light: :class:`~space.frame_noise.ShotNoise`
learns the sensor's from the brackets' t_n frames) combined with the calibration's reprojection
RMS, which each spot also gives apart (``model_sigma_px``): that error is the camera model's at
that place, common to the frames of a bracket, so a consumer counts it once per bracket
(:func:`space.fusion.measurement.frame_sigma_px`), not once per frame. The radiometry is
measured as the bracket step measures it, its ROIs placed for the middle of the frames used
(a moving spot's light then lies inside the ROI in each of them), and each of the frame's
spots takes the radiometry of the spot it is (one to one, within ``MATCH_PX``: a robot moves a
few pixels in half a bracket); a spot without one is a bearing only.

Bad input has defined outcomes, each counted in :attr:`FrameStep.counts` and none an error:
a frame of an earlier bracket than the present one, or of the present one at or before the
last frame taken (twice, out of order), is dropped (``stale_frame``); a bracket left before its
last frame is abandoned when the next begins (``incomplete_bracket``: no full estimate is made
from it); a t_n frame whose bracket has no reference frame (lost) gives bearings only
(``no_reference``), never a distance against another bracket's reference.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from space.camera_step import CameraStep, StepResult
from space.frame_noise import ShotNoise
from space.messages import Observation, Spot
from space.spots import BracketSpots, FrameCentroid, measure_frame

FRAME_DROPS = ("stale_frame", "incomplete_bracket", "no_reference")
_RELATIVE = 0.1  # a frame within this of t_r is the reference
MATCH_PX = 8.0  # a frame's spot and a ranged spot at the frames' middle this close are one


@dataclass(frozen=True, eq=False)
class FrameOutcome:
    """What one frame gave: its observation (None: dropped, ``dropped`` says why) and, for a
    bracket's last frame with every frame there, the bracket's own result."""

    observation: Observation | None
    bracket: StepResult | None = None
    dropped: str | None = None


@dataclass
class _Cycle:
    sequence: int
    exposures_s: tuple[float, ...]
    frames: list[tuple[int, np.ndarray, float, int]] = field(default_factory=list)
    reference: int | None = None  # position in ``frames`` of the latest reference frame
    centroids: list[tuple[int, tuple[FrameCentroid, ...]]] = field(default_factory=list)
    centroid_exposures_s: list[float] = field(default_factory=list)  # those frames' exposures
    reference_centroids: tuple[float, tuple[FrameCentroid, ...]] | None = None

    @property
    def count(self) -> int:
        return len(self.exposures_s)

    @property
    def last_index(self) -> int:
        return self.frames[-1][0] if self.frames else -1


class FrameStep:
    """Frames of one camera, one at a time -> per-frame observations (see the module notes).

    Brackets are numbered by the wrapped step's ``sequence``: :meth:`begin` starts the next
    (its frames are ``step.exposures_s``, the reference first); :meth:`frame` takes frame
    ``index`` of bracket ``sequence``."""

    def __init__(self, step: CameraStep) -> None:
        self.step = step
        self.counts: Counter[str] = Counter()
        self.noise = ShotNoise()
        self._cycle: _Cycle | None = None

    def begin(self) -> tuple[int, tuple[float, ...]]:
        """Start the next bracket: (its sequence, the exposures to capture, s)."""
        cycle = self._cycle
        if cycle is not None and cycle.frames and cycle.last_index < cycle.count - 1:
            self.counts["incomplete_bracket"] += 1
            if cycle.sequence == self.step.sequence:
                self.step.sequence += 1
        exposures = self.step.exposures_s
        self._cycle = _Cycle(self.step.sequence, exposures)
        return self.step.sequence, exposures

    def _is_reference(self, exposure_s: float) -> bool:
        t_r = self.step.configured.reference_exposure_s
        return abs(exposure_s - t_r) <= _RELATIVE * t_r

    def frame(
        self,
        sequence: int,
        index: int,
        image: np.ndarray,
        exposure_s: float,
        timestamp_ns: int,
    ) -> FrameOutcome:
        """Frame ``index`` of bracket ``sequence``: (H, W) grey image, exposure applied (s),
        mid-exposure time (ns). BracketError for a frame the step cannot use (size, type)."""
        cycle = self._cycle
        if cycle is None or sequence != cycle.sequence or index <= cycle.last_index:
            self.counts["stale_frame"] += 1
            return FrameOutcome(None, dropped="stale_frame")
        if not 0 <= index < cycle.count:
            self.counts["stale_frame"] += 1
            return FrameOutcome(None, dropped="stale_frame")
        self.step._check_size([image])
        entry = (index, image, float(exposure_s), int(timestamp_ns))
        cycle.frames.append(entry)
        reference = self._is_reference(exposure_s)
        if reference:
            cycle.reference = len(cycle.frames) - 1
            return FrameOutcome(self._bearings(cycle, entry))
        if cycle.reference is None:
            self.counts["no_reference"] += 1
            observation = self._bearings(cycle, entry)
            if index == cycle.count - 1:
                self.step.sequence += 1
                self._learn(cycle)
            return FrameOutcome(observation)
        last = index == cycle.count - 1 and len(cycle.frames) == cycle.count
        used = cycle.frames if last else [cycle.frames[cycle.reference], entry]
        # Radiometry as the bracket step does it (the ROIs placed for the frames' middle, where
        # a moving spot's light lies in every one of them); pixels from this frame alone.
        measured = self.step.measure(
            [f[1] for f in used], [f[2] for f in used], [f[3] for f in used]
        )
        # The bracket's detection ran on this frame when it is the longest of those used: the
        # frame's own centroids start from its peaks instead of searching the frame again.
        detected = measured.bracket if used[measured.bracket.detection_index] is entry else None
        found = self._found(image, detected)
        cycle.centroids.append((entry[3], found))
        cycle.centroid_exposures_s.append(entry[2])
        spots = self._with_ranges(
            self._bare_spots(found, cycle, entry[2]), measured.spots, tuple(f[0] for f in used)
        )
        observation = self._message(cycle, entry, spots, measured.start_ns, measured.span_ns)
        bracket = None
        if last:
            bracket = self.step.finish(measured.bracket, self.step.observation_of(measured))
        elif index == cycle.count - 1:
            self.step.sequence += 1  # a bracket short of a frame gives no full estimate
        if index == cycle.count - 1:
            self._learn(cycle)
        return FrameOutcome(observation, bracket)

    def _learn(self, cycle: _Cycle) -> None:
        """The shot noise from the bracket's t_n frames (the next brackets' σ use it)."""
        self.noise.add_bracket(
            cycle.centroids,
            self.step.response.saturation_level,
            cycle.reference_centroids,
            cycle.centroid_exposures_s,
        )

    def _found(
        self, image: np.ndarray, detected: BracketSpots | None = None
    ) -> tuple[FrameCentroid, ...]:
        step = self.step
        return measure_frame(
            image,
            step.response,
            max_spots=step.settings.max_spots,
            min_signal=step.settings.min_signal,
            settings=step.settings.spots,
            detected=detected,
        )

    def _with_ranges(
        self, bare: tuple[Spot, ...], ranged: tuple[Spot, ...], frames: tuple[int, ...]
    ) -> tuple[Spot, ...]:
        """The frame's spots ``bare`` (bearings), each with the radiometry of the ranged spot
        (pixels at the frames' middle) it is, one to one within ``MATCH_PX``, its radiometry
        from ``frames``; the others bearings only."""
        spots = list(bare)
        if not spots or not ranged:
            return tuple(spots)
        here = np.array([[s.u_px, s.v_px] for s in spots])
        there = np.array([[s.u_px, s.v_px] for s in ranged])
        cost = np.linalg.norm(here[:, None, :] - there[None, :, :], axis=2)
        rows, cols = linear_sum_assignment(np.minimum(cost, 1e6))
        for i, j in zip(rows.tolist(), cols.tolist(), strict=True):
            if cost[i, j] <= MATCH_PX:
                r = ranged[j]
                spots[i] = dataclasses.replace(
                    r, u_px=spots[i].u_px, v_px=spots[i].v_px, sigma_px=spots[i].sigma_px,
                    ray_world=spots[i].ray_world, theta_c_rad=spots[i].theta_c_rad,
                    range_frames=frames, information_share=spots[i].information_share,
                )  # fmt: skip
        return tuple(spots)

    def _bearings(self, cycle: _Cycle, entry: tuple[int, np.ndarray, float, int]) -> Observation:
        """The spots of one frame alone: pixels, σ and rays, no radiometry."""
        _, image, exposure_s, timestamp_ns = entry
        found = self._found(image)
        if self._is_reference(exposure_s):
            cycle.reference_centroids = (exposure_s, found)
        else:
            cycle.centroids.append((timestamp_ns, found))
            cycle.centroid_exposures_s.append(exposure_s)
        spots = self._bare_spots(found, cycle, exposure_s)
        half = round(exposure_s * 5e8)
        return self._message(cycle, entry, spots, max(timestamp_ns - half, 0), 2 * half)

    def _bare_spots(
        self, found: tuple[FrameCentroid, ...], cycle: _Cycle, exposure_s: float
    ) -> tuple[Spot, ...]:
        """The frame's centroids (its exposure ``exposure_s``) as bearings: pixel, σ, ray."""
        if not found:
            return ()
        step, noise = self.step, self.noise
        share = noise.information_share(exposure_s, cycle.exposures_s)
        pixels = np.array([[c.u_px, c.v_px] for c in found])
        rays, thetas = step.camera.rays_and_off_axis(pixels)
        saturation = step.response.saturation_level
        out = []
        for c, ray, theta in zip(found, rays, thetas, strict=True):
            flags = ("saturated", "no_estimate") if c.peak_grey >= saturation else ("no_estimate",)
            out.append(
                Spot(
                    u_px=c.u_px,
                    v_px=c.v_px,
                    sigma_px=math.hypot(noise.sigma_px(c), step.model_sigma_px),
                    ray_world=tuple(float(x) for x in ray),
                    theta_c_rad=float(theta),
                    slope=0.0,
                    slope_residual=0.0,
                    distance_m=None,
                    sigma_m=None,
                    current_ma=step.current_ma,
                    flags=flags,
                    model_sigma_px=step.model_sigma_px,
                    information_share=share,
                )
            )
        return tuple(out)

    def _message(
        self,
        cycle: _Cycle,
        entry: tuple[int, np.ndarray, float, int],
        spots: tuple[Spot, ...],
        start_ns: int,
        span_ns: int,
    ) -> Observation:
        step = self.step
        index, _, exposure_s, timestamp_ns = entry
        return Observation(
            room=step.room_id,
            camera=step.camera_id,
            sequence=cycle.sequence,
            timestamp_ns=max(timestamp_ns, 0),
            reference_exposure_s=step.configured.reference_exposure_s,
            exposures_s=cycle.exposures_s[1:],
            adapted=step.adapted,
            spots=spots,
            span_ns=span_ns,
            frame_index=index,
            frame_count=cycle.count,
            frame_exposure_s=exposure_s,
            span_start_ns=start_ns,
        )
