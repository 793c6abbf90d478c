"""A camera's shot noise, learned from its own frames, so that a frame's centroid σ follows
its light.

A single frame's centroid σ from its window's border (:func:`space.spots.measure_frame`)
holds the background's noise only. The spot's own photons add shot noise whose variance per
pixel grows with the light there: the centroid's variance gains ``q · shot_px2`` per axis,
where ``shot_px2`` = Σ w (x − u)² / (Σ w)² is the frame's own (it grows as 1/light: a 2 ms
reference frame with a fifth of a 10 ms frame's light has √5 times its shot-limited σ) and
``q`` (linear units of variance per linear unit of light) is the sensor's, the same for every
frame of the camera, and unknown to the calibration.

:class:`ShotNoise` measures ``q`` from the brackets: the three or more t_n frames of a
bracket see each spot a few milliseconds apart, so a spot's centroid in the middle one of
three, less the straight line (in time) through the other two, holds no motion, only the
three frames' noise: E[e²] per axis = Σ c_k² (bg_k² + q · shot_k) with the line's weights c.
The estimate is Σ (e² − background part) / Σ shot part over the last ``window`` spots (those
beyond ten times the median e² left out: two spots taken for one, a neighbour's light);
until ``min_samples`` spots it is 0 and frames keep their border-limited σ.

How a spot's centroid variance goes with the exposure t, as t^-p, it measures too, from each
bracket's reference frame against its t_n frames (p: the regression through the origin of
ln(σ_r² / σ_n²) on ln(t_n / t_r), with the σ as :meth:`ShotNoise.sigma_px` gives them now):
shot noise alone gives p = 1, the background's noise alone nearly 2. A frame's share of its
bracket's information on a spot's pixel is then t^p / Σ t_j^p over the bracket's exposures
(:meth:`ShotNoise.information_share`; p = 1, the share of the light, until measured).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence

import numpy as np

from space.spots import FrameCentroid

MATCH_PX = 4.0  # the same spot in frames of one bracket (a few ms apart) is this close
ISOLATION_PX = 20.0  # a spot with another this close shares its light: not a sample
OUTLIER_FACTOR = 10.0  # samples beyond this times the median e² are left out
PAIR_PX = 8.0  # a spot in the reference frame and in a t_n frame 10-40 ms later
EXPONENT_RANGE = (0.5, 3.0)


class ShotNoise:
    """The shot-noise variance per unit of light ``q`` of one camera (see the module notes).

    :meth:`add_bracket` takes a bracket's t_n frames' centroids; :meth:`sigma_px` is a frame
    centroid's σ per axis with its shot noise."""

    def __init__(self, window: int = 500, min_samples: int = 30) -> None:
        self.min_samples = min_samples
        self._samples: deque[tuple[float, float, float]] = deque(maxlen=window)
        self._q = 0.0
        # (ln(t_n / t_r), the reference's background σ² and shot, the t_n frame's)
        self._pairs: deque[tuple[float, float, float, float, float]] = deque(maxlen=3 * window)
        self._p = 1.0

    @property
    def variance_per_light(self) -> float:
        """``q``, linear units (0 until enough samples)."""
        return self._q

    @property
    def samples(self) -> int:
        return len(self._samples)

    @property
    def exponent(self) -> float:
        """p: a centroid's variance goes as exposure^-p (1 until measured)."""
        return self._p

    def information_share(self, exposure_s: float, exposures_s: Sequence[float]) -> float:
        """A frame's share of its bracket's information on a spot's pixel: t^p / Σ t_j^p for
        the frame's exposure ``exposure_s`` among the bracket's ``exposures_s`` (s)."""
        p = self._p
        total = sum(t**p for t in exposures_s)
        return min(exposure_s**p / total, 1.0) if total > 0 else 1.0

    def sigma_px(self, centroid: FrameCentroid) -> float:
        """The centroid's σ per axis (px): its border-limited σ and its shot noise."""
        return math.sqrt(centroid.sigma_px**2 + self._q * centroid.shot_px2)

    def add_bracket(
        self,
        frames: Sequence[tuple[int, Sequence[FrameCentroid]]],
        saturation_grey: int,
        reference: tuple[float, Sequence[FrameCentroid]] | None = None,
        exposures_s: Sequence[float] = (),
    ) -> int:
        """Learn from one bracket's t_n frames, each (mid-exposure time ns, its centroids), in
        capture order, their exposures ``exposures_s`` (s), and its reference frame (its
        exposure, its centroids; None: lost); spots at or above ``saturation_grey`` are left
        out. Returns the samples of the shot noise taken."""
        if reference is not None and len(exposures_s) == len(frames):
            self._add_pairs(reference, frames, exposures_s, saturation_grey)
        taken = 0
        for (t1, a), (t2, b), (t3, c) in zip(frames, frames[1:], frames[2:], strict=False):
            if not t1 < t2 < t3:
                continue
            w3 = (t2 - t1) / (t3 - t1)
            w1 = 1.0 - w3
            for spot in b:
                if spot.peak_grey >= saturation_grey or _crowded(spot, b):
                    continue
                first, last = _nearest(spot, a), _nearest(spot, c)
                if first is None or last is None:
                    continue
                if max(first.peak_grey, last.peak_grey) >= saturation_grey:
                    continue
                eu = spot.u_px - w1 * first.u_px - w3 * last.u_px
                ev = spot.v_px - w1 * first.v_px - w3 * last.v_px
                background = spot.sigma_px**2 + (w1 * first.sigma_px) ** 2
                background += (w3 * last.sigma_px) ** 2
                shot = spot.shot_px2 + w1 * w1 * first.shot_px2 + w3 * w3 * last.shot_px2
                if shot > 0:
                    self._samples.append((eu * eu + ev * ev, 2.0 * background, 2.0 * shot))
                    taken += 1
        if taken:
            self._q = self._estimate()
        return taken

    def _add_pairs(self, reference, frames, exposures_s, saturation_grey: int) -> None:
        t_r, spots = reference
        added = False
        for spot in spots:
            if spot.peak_grey >= saturation_grey or _crowded(spot, spots):
                continue
            for (_, others), t_n in zip(frames, exposures_s, strict=True):
                other = _nearest(spot, others, PAIR_PX)
                if other is None or other.peak_grey >= saturation_grey or not t_n > t_r:
                    continue
                self._pairs.append(
                    (math.log(t_n / t_r), spot.sigma_px**2, spot.shot_px2,
                     other.sigma_px**2, other.shot_px2)
                )  # fmt: skip
                added = True
        if added and len(self._pairs) >= self.min_samples:
            x, bg_r, shot_r, bg_n, shot_n = np.array(self._pairs).T
            y = np.log((bg_r + self._q * shot_r) / (bg_n + self._q * shot_n))
            p = float(np.sum(x * y) / np.sum(x * x))
            self._p = min(max(p, EXPONENT_RANGE[0]), EXPONENT_RANGE[1])

    def _estimate(self) -> float:
        if len(self._samples) < self.min_samples:
            return 0.0
        e2, background, shot = np.array(self._samples).T
        keep = e2 <= OUTLIER_FACTOR * np.median(e2)
        return max(float(np.sum(e2[keep] - background[keep]) / np.sum(shot[keep])), 0.0)


def _nearest(
    spot: FrameCentroid, others: Sequence[FrameCentroid], within_px: float = MATCH_PX
) -> FrameCentroid | None:
    """The one of ``others`` within ``within_px`` of ``spot``, if exactly one is."""
    near = [o for o in others if math.hypot(o.u_px - spot.u_px, o.v_px - spot.v_px) <= within_px]
    return near[0] if len(near) == 1 else None


def _crowded(spot: FrameCentroid, frame: Sequence[FrameCentroid]) -> bool:
    return any(
        o is not spot and math.hypot(o.u_px - spot.u_px, o.v_px - spot.v_px) < ISOLATION_PX
        for o in frame
    )
