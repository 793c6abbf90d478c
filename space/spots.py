"""Finding IRED spots and measuring them in one exposure bracket (pure).

Spots are found on raw grey levels (the response is monotone, so thresholds carry over) and
measured on linearised, background-subtracted pixels.

:func:`measure_bracket` is the camera node's hot path. It reads each frame's full area at most
once, on the longest exposure only: a block-maximum view (every ``decimation`` × ``decimation``
block reduced to its brightest pixel, so no spot can fall between samples) is thresholded
against a background and noise level taken from a sparse sample of pixels. Everything after
that works on small windows: a sub-pixel centroid from a window around each peak, then one ROI
per spot, the same in every frame, and E_r (eq. 1) per exposure from the ROI pixels alone. Only
ROI pixels are ever linearised, which is where the speed comes from.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from space.errors import ConfigError, SpaceError
from space.radiometry import (
    DifferentialModel,
    DistanceEstimate,
    RoiStack,
    roi_box,
    slope_shared_reference,
    slope_through_origin,
)
from space.response import InverseResponse

# Canonical order of per-spot flags.
FLAGS = (
    "saturated",  # a t_n was left out because spot pixels saturate in it
    "reference_saturated",  # the reference frame saturates: no slope
    "no_estimate",  # no slope (reference saturated or no usable t_n)
    "clipped",  # the ROI is cut by the image border
    "crowded",  # the ROI was shrunk so as not to overlap another spot's
    "border",  # the centroid window is cut by the image border: light is missing
    "low_signal",  # slope not positive or below low_signal_snr standard deviations
    "inconsistent",  # E_r does not grow linearly with exposure (the IRED changed mid-bracket)
)
# A spot with one of these flags has no usable slope (or its light is cut), so no distance.
NO_DISTANCE_FLAGS = ("no_estimate", "inconsistent", "border")
# How far a frame's exposure may be from the reference exposure and still be the reference.
REFERENCE_TOLERANCE = 0.1
_KERNEL_3X3 = np.ones((3, 3), np.uint8)
_MAX_CHANNELS = 512  # OpenCV's limit (CV_CN_MAX)


class BracketError(SpaceError):
    """A bracket's frames or exposures are malformed (size, type, count, exposures)."""


def brightest_spot(image: np.ndarray, blur_px: int = 5) -> tuple[int, int, int]:
    """Column, row and blurred grey level of the brightest blob in a raw frame (H, W)."""
    blurred = cv2.blur(image, (blur_px, blur_px))
    _, peak, _, (u, v) = cv2.minMaxLoc(blurred)
    return int(u), int(v), int(peak)


def centroid(
    linear: np.ndarray, centre_px: tuple[int, int], radius_px: int, background: float
) -> tuple[float, float]:
    """Intensity-weighted centroid (u, v) in pixels of a window around ``centre_px``.

    ``linear``: (H, W) linearised frame; pixels below ``background`` weigh nothing. Pixel
    centres are at integer coordinates (OpenCV's convention).
    """
    u0, v0 = centre_px
    h, w = linear.shape
    r0, r1 = max(v0 - radius_px, 0), min(v0 + radius_px + 1, h)
    c0, c1 = max(u0 - radius_px, 0), min(u0 + radius_px + 1, w)
    window = np.clip(linear[r0:r1, c0:c1].astype(np.float64) - background, 0.0, None)
    total = float(window.sum())
    if total <= 0:
        return float(u0), float(v0)
    rows = np.arange(r0, r1, dtype=np.float64)
    cols = np.arange(c0, c1, dtype=np.float64)
    v = float(window.sum(axis=1) @ rows) / total
    u = float(window.sum(axis=0) @ cols) / total
    return u, v


# --- settings and results ------------------------------------------------------------------


@dataclass(frozen=True)
class SpotSettings:
    """Detection and measurement knobs of :func:`measure_bracket` (grey levels are raw).

    ``decimation``: block size of the detection view (px). ``noise_sigmas``: detection
    threshold above the background in background standard deviations (the threshold is the
    larger of this and ``min_signal``). ``min_pixels``: full-resolution pixels above the
    threshold a detection needs (rejects hot pixels). ``valley``: two peaks are one spot when
    the linearised level between them never drops below this fraction of the weaker peak.
    ``min_separation_px``: centroids closer than this are one spot. ``max_centroid_radius_px``:
    largest centroid window half-size. ``centroid_threshold_sigmas``: window pixels count only
    above the window's border level plus this many of its standard deviations.
    ``low_signal_snr``: a slope below this many of its standard deviations is ``low_signal``.
    ``inconsistent_rel``/``inconsistent_chi2``: a slope fit is inconsistent when its RMS
    residual exceeds this fraction of the fitted ΔE_r's RMS and its reduced χ² exceeds this.
    Exposure advice: spots' brightest pixels should stay below ``headroom`` of the saturation
    level and reach ``dim_fraction`` of it (aiming at ``target_fraction``); the longest t_n
    stays within [``min_tn_ratio`` · t_r, ``max_exposure_s``]; changes under ``hysteresis``
    (relative) are not suggested.
    """

    decimation: int = 4
    noise_sigmas: float = 6.0
    min_pixels: int = 2
    valley: float = 0.6
    min_separation_px: float = 3.0
    max_centroid_radius_px: int = 20
    centroid_threshold_sigmas: float = 2.0
    low_signal_snr: float = 5.0
    inconsistent_rel: float = 0.05
    inconsistent_chi2: float = 16.0
    headroom: float = 0.8
    dim_fraction: float = 0.2
    target_fraction: float = 0.5
    min_tn_ratio: float = 1.5
    max_exposure_s: float = 0.02
    hysteresis: float = 0.1

    def __post_init__(self) -> None:
        if self.decimation < 1:
            raise ConfigError(f"spot settings: decimation must be >= 1, got {self.decimation}")
        if not 0 < self.dim_fraction < self.target_fraction < self.headroom <= 1:
            raise ConfigError(
                "spot settings: need 0 < dim_fraction < target_fraction < headroom <= 1"
            )


@dataclass(frozen=True, eq=False)
class MeasuredSpot:
    """One IRED spot in one bracket.

    ``u_px, v_px``: sub-pixel centroid (OpenCV convention, pixel centres at integers);
    ``sigma_px``: its standard deviation per axis. ``box``: the ROI ``(row0, row1, col0,
    col1)``, the same in every frame. Per exposure, in bracket order, all (M,): ``e_r`` (eq. 1
    over ``box`` with A = roi_px²), ``e_r_variance``, ``saturated_px``
    (saturated pixels in the ROI), ``used`` (the t_n in the slope). ``slope``: ΔE_r/Δt through
    the origin (linear units per second), ``sigma_slope``, ``slope_residual`` (RMS, ΔE_r
    units); NaN when there is no estimate. ``border_level``, ``border_variance``: (M,) the
    background per pixel (linear) beyond roi_px/4 of the centroid and the variance of that
    mean (:attr:`border_slope`: its slope against Δt). ``exposures_s``, ``reference_index``:
    the bracket's, as in :class:`BracketSpots`. ``peak_grey``: the
    brightest raw grey level in the longest exposure. ``flags``: names from :data:`FLAGS`,
    in that order.
    """

    u_px: float
    v_px: float
    sigma_px: float
    box: tuple[int, int, int, int]
    e_r: np.ndarray
    e_r_variance: np.ndarray
    saturated_px: np.ndarray
    used: np.ndarray
    slope: float
    sigma_slope: float
    slope_residual: float
    border_level: np.ndarray
    border_variance: np.ndarray
    exposures_s: np.ndarray
    reference_index: int
    peak_grey: int
    flags: tuple[str, ...]

    def has(self, flag: str) -> bool:
        return flag in self.flags

    @cached_property
    def _border_fit(self) -> tuple[float, float]:
        used = self.used
        if not used.any():
            return float("nan"), float("nan")
        t, ref = self.exposures_s, self.reference_index
        level, var = self.border_level, self.border_variance
        slope, sigma, _ = slope_through_origin(
            t[used] - t[ref], level[used] - level[ref], np.diag(var[used]) + var[ref]
        )
        return slope, sigma

    @property
    def border_slope(self) -> float:
        """Slope of the background level per pixel against Δt over the t_n of the spot's
        slope (linear units per second; NaN without any), computed when first asked for.
        Ambient light that changed since calibration departs from the calibration's."""
        return self._border_fit[0]

    @property
    def sigma_border_slope(self) -> float:
        """Standard deviation of :attr:`border_slope`."""
        return self._border_fit[1]


@dataclass(frozen=True, eq=False)
class BracketSpots:
    """Every spot found in one bracket, brightest first.

    ``exposures_s``: (M,) as given; ``reference_index``: the t_r frame. ``background_grey``,
    ``noise_grey``, ``threshold_grey``: the detection frame's background level, its standard
    deviation and the detection threshold (raw grey levels). ``suggested_exposures_s``: the
    bracket to use next (t_r unchanged, the t_n scaled), equal to ``exposures_s`` when no
    change is needed; ``suggestion``: ``""``, ``"shorter"`` (a spot saturates or would) or
    ``"longer"`` (every spot is dim). ``detection_index``: the frame spots were found on (the
    longest exposure); ``peaks``: the brightest pixels (u, v) detection found there, brightest
    first (:func:`measure_frame` of that frame can start from them instead of detecting again);
    ``alone``: per peak, that frame's own centroid in its first window, which the bracket's
    window measured on the way (u, v, σ px (NaN: no spot), half-size px, shot px²), where it
    is the one :func:`measure_frame` finds, else None (measured there again).
    """

    spots: tuple[MeasuredSpot, ...]
    exposures_s: np.ndarray
    reference_index: int
    background_grey: float
    noise_grey: float
    threshold_grey: float
    suggested_exposures_s: tuple[float, ...]
    suggestion: str = ""
    detection_index: int = -1
    peaks: tuple[tuple[int, int], ...] = ()
    alone: tuple[_Alone | None, ...] = ()

    @property
    def adapted(self) -> bool:
        return bool(self.suggestion)


# --- validation -----------------------------------------------------------------------------


def _check_bracket(
    frames: Sequence[np.ndarray],
    exposures_s: Sequence[float] | np.ndarray,
    response: InverseResponse,
    reference_exposure_s: float,
) -> tuple[np.ndarray, int]:
    """Exposures as (M,) float64 and the reference index; raises BracketError."""
    m = len(frames)
    if m < 2:
        raise BracketError(f"bracket: {m} frame(s), at least a reference and one t_n needed")
    first = frames[0]
    for i, frame in enumerate(frames):
        if not isinstance(frame, np.ndarray) or frame.ndim != 2 or frame.size == 0:
            shape = getattr(frame, "shape", type(frame).__name__)
            raise BracketError(f"bracket frame {i}: expected a grey (H, W) array, got {shape}")
        if frame.dtype not in (np.uint8, np.uint16):
            raise BracketError(f"bracket frame {i}: dtype {frame.dtype}, expected uint8 or uint16")
        if frame.shape != first.shape or frame.dtype != first.dtype:
            raise BracketError(
                f"bracket frame {i}: {frame.shape[1]}x{frame.shape[0]} {frame.dtype}, expected "
                f"{first.shape[1]}x{first.shape[0]} {first.dtype} like frame 0"
            )
    if response.bits > 8 * first.itemsize:
        raise BracketError(
            f"bracket: {first.dtype} frames cannot hold the response's {response.bits}-bit levels"
        )
    t = np.asarray(exposures_s, dtype=np.float64).reshape(-1)
    if t.shape != (m,):
        raise BracketError(f"bracket: {t.size} exposures for {m} frames")
    if not np.all(np.isfinite(t) & (t > 0)):
        raise BracketError(f"bracket: exposures must be positive seconds, got {t.tolist()}")
    ref = int(np.argmin(np.abs(t - reference_exposure_s)))
    if abs(t[ref] - reference_exposure_s) > REFERENCE_TOLERANCE * reference_exposure_s:
        raise BracketError(
            f"bracket: no frame at the reference exposure {reference_exposure_s * 1e3:g} ms "
            f"(exposures {', '.join(f'{x * 1e3:g}' for x in t)} ms)"
        )
    if not np.any(t > t[ref]):
        raise BracketError("bracket: no exposure is longer than the reference")
    return t, ref


# --- detection ------------------------------------------------------------------------------


def _max_rows(image: np.ndarray, factor: int) -> np.ndarray:
    h = image.shape[0]
    n = h // factor
    parts = []
    if n:
        out = cv2.max(image[0 : n * factor : factor], image[1 : n * factor : factor])
        for k in range(2, factor):  # in place: fresh large arrays cost page faults
            cv2.max(out, image[k : n * factor : factor], dst=out)
        parts.append(out)
    if n * factor < h:
        parts.append(image[n * factor :].max(axis=0, keepdims=True))
    return parts[0] if len(parts) == 1 else np.vstack(parts)


def block_max(image: np.ndarray, factor: int) -> np.ndarray:
    """Brightest pixel of each ``factor`` × ``factor`` block of ``image`` (H, W).

    Returns (ceil(H/factor), ceil(W/factor)); the last row and column of blocks may be partial.
    """
    if factor == 1:
        return image
    return cv2.transpose(_max_rows(cv2.transpose(_max_rows(image, factor)), factor))


def background_level(image: np.ndarray, samples: int = 8000) -> tuple[float, float]:
    """Median grey level and a robust standard deviation of a sparse sample of ``image``.

    About ``samples`` pixels on a regular grid; spots cover too few of them to move the
    percentiles. The deviation is half the 16–84 % spread (floor 0.5 grey level).
    """
    h, w = image.shape
    step = max(1, int(math.sqrt(h * w / samples)))
    sample = image[step // 2 :: step, step // 2 :: step].ravel()
    cdf = np.cumsum(np.bincount(sample))
    p16, p50, p84 = np.searchsorted(cdf, np.array([0.16, 0.5, 0.84]) * sample.size)
    return float(p50), max(0.5 * float(p84 - p16), 0.5)


def _same_spot(
    small: np.ndarray,
    table: np.ndarray,
    a: tuple[int, int],
    b: tuple[int, int],
    bg: float,
    valley: float,
) -> bool:
    """Whether peaks ``a`` and ``b`` (row, col) of the block-max view are one spot: the
    linearised level along the segment between them stays above ``valley`` of the weaker."""
    n = max(abs(a[0] - b[0]), abs(a[1] - b[1]))
    if n <= 1:
        return True
    floor = bg + valley * (min(table[small[a]], table[small[b]]) - bg)
    if table[small[(a[0] + b[0]) // 2, (a[1] + b[1]) // 2]] < floor:
        return False
    k = np.arange(n + 1)
    rr = a[0] + ((b[0] - a[0]) * k + n // 2) // n
    cc = a[1] + ((b[1] - a[1]) * k + n // 2) // n
    return bool(table[small[rr, cc]].min() >= floor)


def find_peaks(
    image: np.ndarray,
    table: np.ndarray,
    threshold_grey: float,
    background_linear: float,
    max_spots: int,
    settings: SpotSettings,
) -> list[tuple[int, int]]:
    """Full-resolution peaks (column, row) of distinct spots in a raw frame (H, W), brightest
    first, at most ``max_spots``. ``table``: the inverse response (grey level -> linear)."""
    f = settings.decimation
    small = block_max(image, f)
    level = math.ceil(threshold_grey)
    top = int(small.max())
    if top >= table.size:
        raise BracketError(
            f"bracket: grey level {top} exceeds the response's {table.size}-level table"
        )
    if level > top:
        return []
    flat = small.ravel()
    idx = np.flatnonzero(flat >= level)
    values = flat[idx]
    local_max = values == cv2.dilate(small, _KERNEL_3X3).ravel()[idx]
    idx, values = idx[local_max], values[local_max]
    cap = 64 * max(max_spots, 1)
    if idx.size > cap:
        keep = np.argpartition(values, -cap)[-cap:]
        idx, values = idx[keep], values[keep]
    order = np.argsort(-values.astype(np.int64), kind="stable")
    ws = small.shape[1]
    accepted: list[tuple[int, int]] = []
    for i in idx[order]:
        cand = (int(i) // ws, int(i) % ws)
        if any(
            _same_spot(small, table, cand, a, background_linear, settings.valley) for a in accepted
        ):
            continue
        accepted.append(cand)
        if len(accepted) == max_spots:
            break
    h, w = image.shape
    peaks = []
    for r, c in accepted:
        r0, r1 = max((r - 1) * f, 0), min((r + 2) * f, h)
        c0, c1 = max((c - 1) * f, 0), min((c + 2) * f, w)
        _, _, _, (u, v) = cv2.minMaxLoc(image[r0:r1, c0:c1])
        window = image[max(r0 + v - 2, 0) : r0 + v + 3, max(c0 + u - 2, 0) : c0 + u + 3]
        if np.count_nonzero(window >= level) >= settings.min_pixels:
            peaks.append((c0 + u, r0 + v))
    return peaks


# --- centroid -------------------------------------------------------------------------------


def _window(shape: tuple[int, int], u: int, v: int, radius: int) -> tuple[int, int, int, int]:
    h, w = shape
    return max(v - radius, 0), min(v + radius + 1, h), max(u - radius, 0), min(u + radius + 1, w)


# A frame's centroid as :func:`measure_frame` finds it: (u px, v px, sigma px (NaN: no spot),
# window half-size px, shot px² per linear unit).
_Alone = tuple[float, float, float, int, float]


@dataclass(frozen=True)
class _Centroid:
    u_px: float
    v_px: float
    sigma_px: float
    radius_px: int
    centre_px: tuple[int, int]  # (u, v) of the window's centre pixel, where the ROI is centred
    peak_linear: np.ndarray  # (M,) brightest linear value in the window per frame
    window_saturated: np.ndarray  # (M,) saturated pixels in the window per frame
    shot_px2: float = 0.0  # centroid variance per axis per unit of shot-noise variance (px²/linear)
    alone: _Alone | None = None  # the detection frame's own centroid, if the window is its own


def _radius(raw: np.ndarray, table: np.ndarray, bg_linear: float, settings: SpotSettings) -> int:
    """Centroid window half-size from the spot's area above half its peak, counted on the raw
    window ``raw`` (h, w) at the grey level where the linear level is half-way up."""
    half = 0.5 * (float(table[int(raw.max())]) + bg_linear)
    level = int(np.searchsorted(table, half))
    r_half = math.sqrt(np.count_nonzero(raw >= level) / math.pi)
    return int(min(max(math.ceil(2.5 * r_half) + 2, 3), settings.max_centroid_radius_px))


@functools.lru_cache(maxsize=256)
def _ring(shape: tuple[int, int]) -> np.ndarray:
    """(h, w) uint8 mask of a window's outermost pixels."""
    mask = np.ones(shape, np.uint8)
    mask[1:-1, 1:-1] = 0
    mask.setflags(write=False)
    return mask


@functools.lru_cache(maxsize=256)
def _grid(shape: tuple[int, int]) -> np.ndarray:
    """(5, h·w): 1, column, row, column², row² of each pixel of an (h, w) window, row-major,
    so that one product with per-pixel weights gives their sum and moments."""
    h, w = shape
    rows, cols = np.divmod(np.arange(h * w, dtype=np.float64), w)
    grid = np.stack([np.ones(h * w), cols, rows, cols**2, rows**2])
    grid.setflags(write=False)
    return grid


def _centroid_in(
    raw: np.ndarray,
    response: InverseResponse,
    box: Sequence[int],
    threshold_sigmas: float,
    times_s: np.ndarray | None = None,
    alone: int | None = None,
) -> tuple[float, float, float, np.ndarray, np.ndarray, float, tuple[float, ...] | None]:
    """Weighted centroid over the frames of a raw window stack ``raw`` (h, w, M) at ``box``.

    Each frame's window border gives its background and noise; pixels count by how far their
    linearised level rises above background + ``threshold_sigmas`` noise. Frames with
    saturated window pixels are left out of the position unless every frame has some (then
    those with the fewest count). ``sigma_px`` is the larger of the background-limited
    estimate and the scatter of the frames' own centroids (which carries the shot noise a
    border cannot show).

    ``times_s`` (M,): each frame's mid-exposure time relative to the instant the centroid is
    for (the bracket's timestamp). A moving IRED is in another place in each frame, so the
    frames' centroids are then fitted with a straight line in time — its slope from every
    frame, saturated ones too (a clipped plateau still marks where the spot is) — and the
    centroid is that line at time 0, its σ grown by the extrapolation; otherwise it is the
    weighted mean of the frames, which lies at their weighted mean time.

    ``alone``: the index of a frame whose centroid in this window by itself is wanted as
    well, as the same window of that frame alone would give it (each frame's weights and sums
    are its own: the other frames only join them afterwards).

    Returns (u, v, sigma_px, peak linear value per frame (M,), saturated pixels per frame
    (M,), shot, that frame's (u, v, sigma_px, shot) or None); sigma is NaN when no pixel
    rises above the threshold. ``shot`` (px² per
    linear unit): Σ w (x − u)² / (Σ w)² per axis over the weights w, the centroid's variance
    per axis for a pixel variance of one linear unit per linear unit of signal (shot noise,
    whose variance grows with the light): times the sensor's variance per unit of light it
    is the shot noise ``sigma_px`` leaves out, which grows as 1/light, so that a frame with a
    fifth of the light has √5 times the shot-limited σ.
    """
    r0, c0 = box[0], box[2]
    h, w, m = raw.shape
    flat = raw.reshape(h * w, m)
    top = cv2.reduce(flat, 0, cv2.REDUCE_MAX).ravel()
    peak = response.inverse[top]
    chosen = None
    if int(top.max()) >= response.saturation_level:
        nsat = np.count_nonzero(flat >= response.saturation_level, axis=0)
        low = int(nsat.min())
        if int(nsat.max()) != low:
            chosen = nsat == low
    else:
        nsat = np.zeros(m, dtype=np.intp)
    if chosen is not None and times_s is None:
        flat = flat[:, chosen]
        alone = None  # that frame may be among those left out
    lin = _linearise(flat, response)  # (h·w, k)
    k = lin.shape[1]
    bg, sd = cv2.meanStdDev(lin.reshape(h, w, k), mask=_ring((h, w)))  # (k, 1), float64
    wts = lin - (bg + threshold_sigmas * sd).astype(np.float32).ravel()
    np.maximum(wts, 0.0, out=wts)
    grid = _grid((h, w))
    # Per-frame weight and first moments (window coordinates); k <= M is a handful, so plain
    # floats from here.
    totals, ufs, vfs = (grid[:3] @ wts).tolist()
    counts = (grid @ (wts > 0)).tolist()  # per frame: n, Σc, Σr, Σc², Σr² above threshold
    noise2 = [x * x for x in sd.ravel().tolist()]
    wcc, wrr = (grid[3:5] @ wts).tolist()
    sums = (totals, ufs, vfs, counts, noise2, wcc, wrr)
    single = None
    if alone is not None:  # that frame's sums alone: what a window of that frame alone gives
        big, u, v, var, shot = _pooled([alone], *sums)
        if big <= 0:
            single = (math.nan, math.nan, math.nan, 0.0)
        elif var >= 0:  # else left to a window of that frame itself
            single = (c0 + u, r0 + v, math.sqrt(var), shot)
    use = list(range(k)) if chosen is None or times_s is None else np.flatnonzero(chosen).tolist()
    big, u, v, var, shot = _pooled(use, *sums)
    if big <= 0:
        return c0 + 0.5 * (w - 1), r0 + 0.5 * (h - 1), math.nan, peak, nsat, 0.0, single
    frames = [
        (i, totals[i], ufs[i] / totals[i], vfs[i] / totals[i]) for i in range(k) if totals[i] > 0
    ]
    du = dv = 0.0  # image velocity (px/s) times the mean time of the frames used
    if times_s is not None:
        t = times_s.tolist()
        all_w = sum(f[1] for f in frames)
        t_all = sum(f[1] * t[f[0]] for f in frames) / all_w
        stt = sum(f[1] * (t[f[0]] - t_all) ** 2 for f in frames) / all_w
        if stt > 0:
            u_all = sum(f[1] * f[2] for f in frames) / all_w
            v_all = sum(f[1] * f[3] for f in frames) / all_w
            bu = sum(f[1] * (t[f[0]] - t_all) * (f[2] - u_all) for f in frames) / all_w / stt
            bv = sum(f[1] * (t[f[0]] - t_all) * (f[3] - v_all) for f in frames) / all_w / stt
            t_use = sum(totals[i] * t[i] for i in use) / big
            du, dv = bu * t_use, bv * t_use
            var *= 1.0 + t_use * t_use / stt  # the intercept of a line fitted at t_all
            frames = [(i, fw, uc - bu * t[i], vc - bv * t[i]) for i, fw, uc, vc in frames]
    chosen_frames = [f for f in frames if f[0] in use]
    if len(chosen_frames) >= 2:
        n = len(chosen_frames)
        uc0, vc0 = u - du, v - dv
        scatter = sum(
            (fw / big) ** 2 * ((uc - uc0) ** 2 + (vc - vc0) ** 2) for _, fw, uc, vc in chosen_frames
        )
        var = max(var, scatter / 2 * n / (n - 1))
    return c0 + u - du, r0 + v - dv, math.sqrt(var), peak, nsat, shot, single


def _pooled(
    use: list[int],
    totals: list[float],
    ufs: list[float],
    vfs: list[float],
    counts: list[list[float]],
    noise2: list[float],
    wcc: list[float],
    wrr: list[float],
) -> tuple[float, float, float, float, float]:
    """The frames ``use`` of a window together, from their per-frame sums (see
    :func:`_centroid_in`): total weight, centroid u, v (window coordinates), its
    background-limited variance per axis and its shot (NaN and 0 without weight)."""
    big = sum(totals[i] for i in use)
    if big <= 0:
        return big, math.nan, math.nan, math.nan, 0.0
    u, v = sum(ufs[i] for i in use) / big, sum(vfs[i] for i in use) / big
    # Σ over pixels above threshold (counted per frame) of the squared distance to (u, v).
    n1, sc, sr, scc, srr = (sum(counts[j][i] for i in use) for j in range(5))
    spread = (srr - 2 * v * sr + v * v * n1) + (scc - 2 * u * sc + u * u * n1)
    var = sum(noise2[i] for i in use) / len(use) * spread / (2 * big**2)
    # The same for weights w: Σ w (x − u)², halved per axis, over (Σ w)².
    moment = sum(wrr[i] + wcc[i] for i in use) - (u * u + v * v) * big
    return big, u, v, var, max(moment, 0.0) / (2 * big**2)


@functools.lru_cache(maxsize=8)
def _lut(response: InverseResponse) -> np.ndarray | None:
    """The inverse response as a float32 ``cv2.LUT`` table (8-bit responses only)."""
    if response.inverse.size != 256:
        return None
    table = response.inverse.astype(np.float32)
    table.setflags(write=False)
    return table


def _linearise(raw: np.ndarray, response: InverseResponse) -> np.ndarray:
    """Grey levels ``raw`` (h, w) or (h, w, M) -> float32 relative irradiance, contiguous; one
    ``cv2.LUT`` for 8-bit frames (a few times faster than a numpy gather), else the
    response's own."""
    lut = _lut(response)
    if raw.dtype != np.uint8 or lut is None or (raw.ndim == 3 and raw.shape[2] > _MAX_CHANNELS):
        return response.linearise(raw)
    return cv2.LUT(raw, lut).reshape(raw.shape)


@dataclass(frozen=True, eq=False)
class _Patch:
    """One region of every frame of the bracket, read from the frames once: ``raw`` (h, w, M)
    grey levels at ``region`` (row0, row1, col0, col1) of the frame, the frames as channels
    of one image so that one OpenCV call serves them all."""

    region: tuple[int, int, int, int]
    raw: np.ndarray

    @classmethod
    def cut(cls, frames: Sequence[np.ndarray], region: tuple[int, int, int, int]) -> _Patch:
        r0, r1, c0, c1 = region
        return cls(region, np.stack([f[r0:r1, c0:c1] for f in frames], axis=-1))

    def holds(self, box: Sequence[int]) -> bool:
        r = self.region
        return r[0] <= box[0] and box[1] <= r[1] and r[2] <= box[2] and box[3] <= r[3]

    def view(self, box: Sequence[int]) -> np.ndarray:
        """(h, w, M) view of ``box`` (frame coordinates, inside the region)."""
        r0, c0 = self.region[0], self.region[2]
        return self.raw[box[0] - r0 : box[1] - r0, box[2] - c0 : box[3] - c0]


def _measure_centroid(
    frames: Sequence[np.ndarray],
    response: InverseResponse,
    peak: tuple[int, int],
    detect: int,
    bg_linear: float,
    roi_px: int,
    settings: SpotSettings,
    times_s: np.ndarray | None = None,
) -> tuple[_Centroid, _Patch]:
    """Centroid of the spot whose brightest pixel in frame ``detect`` is ``peak`` (u, v), and
    a patch of the frames that usually holds the spot's ROI as well (``times_s``: see
    :func:`_centroid_in`).

    The window is centred on the peak pixel, one pixel wider than the spot needs so that the
    true centre's offset from that pixel cannot cut it; it is moved once if the centroid lands
    more than a pixel away (a saturated plateau's first pixel is not its centre). Only the
    window's pixels are linearised.
    """
    shape = frames[0].shape
    u0, v0 = peak
    reach = settings.max_centroid_radius_px
    half = max(roi_px // 2 + 1, reach + 1)  # the ROI centred a pixel away fits too
    patch = _Patch.cut(frames, _window(shape, u0, v0, half))
    r0, r1, c0, c1 = _window(shape, u0, v0, reach)
    radius = _radius(frames[detect][r0:r1, c0:c1], response.inverse, bg_linear, settings) + 1
    cu, cv = u0, v0
    alone: _Alone | None = None
    for moved in range(2):
        box = _window(shape, cu, cv, radius)
        if not patch.holds(box):
            patch = _Patch.cut(frames, _window(shape, cu, cv, half))
        u, v, sigma, peak_linear, nsat, shot, single = _centroid_in(
            patch.view(box),
            response,
            box,
            settings.centroid_threshold_sigmas,
            times_s,
            alone=detect if moved == 0 and len(frames) > 1 else None,
        )
        if moved == 0:
            alone = _alone(single, radius, u0, v0)
        if not math.isfinite(sigma) or (abs(round(u) - cu) <= 1 and abs(round(v) - cv) <= 1):
            break
        cu, cv = round(u), round(v)
    return _Centroid(u, v, sigma, radius, (cu, cv), peak_linear, nsat, shot, alone), patch


def _alone(
    single: tuple[float, float, float, float] | None, radius: int, u0: int, v0: int
) -> _Alone | None:
    """The detection frame's centroid (``single``: (u, v, sigma, shot) in its first window,
    centred on the peak ``u0``, ``v0``) as the frame alone gives it (σ NaN: no spot); None
    where that is not known (``single`` None) or it lands more than a pixel from the peak,
    where the frame alone would move its window."""
    if single is None:
        return None
    u, v, sigma, shot = single
    if math.isfinite(sigma) and (abs(round(u) - u0) > 1 or abs(round(v) - v0) > 1):
        return None
    return (u, v, sigma, radius, shot)


# --- E_r over the ROI -----------------------------------------------------------------------


def _disc(
    box: Sequence[int], centre_px: tuple[float, float], radius_px: float
) -> tuple[tuple[int, int, int, int], np.ndarray] | None:
    """The pixels of ``box`` (row0, row1, col0, col1) within ``radius_px`` of ``centre_px``
    (u, v): their bounding box, relative to ``box``, and (h, w) uint8 mask; None when the box
    holds no whole row or column of it."""
    u, v = centre_px
    r0 = max(box[0], math.ceil(v - radius_px))
    r1 = min(box[1], math.floor(v + radius_px) + 1)
    c0 = max(box[2], math.ceil(u - radius_px))
    c1 = min(box[3], math.floor(u + radius_px) + 1)
    if r1 <= r0 or c1 <= c0:
        return None
    rows = np.arange(r1 - r0) + (r0 - v)
    cols = np.arange(c1 - c0) + (c0 - u)
    mask = np.less_equal.outer(rows * rows, radius_px * radius_px - cols * cols).view(np.uint8)
    return (r0 - box[0], r1 - box[0], c0 - box[2], c1 - box[2]), mask


def roi_irradiance(
    raw: np.ndarray,
    response: InverseResponse,
    *,
    area_px: int,
    centre_px: tuple[float, float],
    exclude_radius_px: float,
    subtract_background: bool = True,
) -> RoiStack:
    """Eq. 1 over one ROI of M frames: ``raw`` (h, w, M) grey levels, frames as channels.

    The same quantities as :func:`space.radiometry.roi_stack_irradiance` with the spot at
    ``centre_px`` (u, v, ROI coordinates), from per-frame sums (OpenCV, in float64): the
    background per pixel is the mean of the ROI pixels beyond ``exclude_radius_px`` of the
    spot (the sky annulus), removed from the disc inside it when ``subtract_background``;
    ``area_px`` is the A of eq. 1.
    """
    lin = _linearise(raw, response)
    h, w, m = raw.shape
    n = h * w
    disc = _disc((0, h, 0, w), centre_px, exclude_radius_px)
    # Per frame: mean and standard deviation over the ROI, then over the disc around the spot.
    roi = np.hstack(cv2.meanStdDev(lin)).tolist()
    if disc is None:
        n_inner, inner = 0, [(0.0, 0.0)] * m
    else:
        (q0, q1, p0, p1), mask = disc
        n_inner = cv2.countNonZero(mask)
        inner = np.hstack(cv2.meanStdDev(lin[q0:q1, p0:p1], mask=mask)).tolist()
    n_ring = n - n_inner
    subtract = subtract_background and n_ring > 0
    out = []  # per frame: e_r, its variance, ring level, ring spread
    for (mean, sd), (mean_in, sd_in) in zip(roi, inner, strict=True):
        level = spread = 0.0
        if n_ring:
            level = (n * mean - n_inner * mean_in) / n_ring
            ring_sq = n * (sd * sd + mean * mean) - n_inner * (sd_in * sd_in + mean_in * mean_in)
            spread = max(ring_sq / n_ring - level * level, 0.0)
        if subtract:
            # A·e_r = Σ_inner − n_inner · level; the level's noise counts n_inner times over.
            e_r = n_inner * (mean_in - level) / area_px
            variance = spread * (n_inner + n_inner**2 / n_ring) / area_px**2
        else:
            e_r = n * mean / area_px
            variance = spread * n / area_px**2
        out.append((e_r, variance, level, spread))
    e_r, variance, level, spread = np.array(out).T
    if int(raw.max()) >= response.saturation_level:
        saturated = np.count_nonzero(raw >= response.saturation_level, axis=(0, 1))
    else:
        saturated = np.zeros(m, dtype=np.intp)
    return RoiStack(
        e_r=e_r,
        background=level if subtract else np.zeros(m),
        border_level=level,
        border_variance=spread / max(n_ring, 1),
        variance=variance,
        pixels=n,
        saturated=saturated,
    )


# --- ROIs -----------------------------------------------------------------------------------


def _overlap(a: list[int], b: list[int]) -> bool:
    return a[0] < b[1] and b[0] < a[1] and a[2] < b[3] and b[2] < a[3]


def separate_boxes(
    centres_px: Sequence[tuple[float, float]], boxes: Sequence[tuple[int, int, int, int]]
) -> tuple[list[tuple[int, int, int, int]], list[bool]]:
    """Shrink overlapping ROIs so that none overlap: each overlapping pair is split at the
    midline between the two centres (u, v), across the axis on which they are further apart.

    Returns the boxes ``(row0, row1, col0, col1)`` and, per box, whether it was shrunk.
    """
    out = [list(b) for b in boxes]
    crowded = [False] * len(out)
    for i in range(len(out)):
        for j in range(i + 1, len(out)):
            if not _overlap(out[i], out[j]):
                continue
            (ui, vi), (uj, vj) = centres_px[i], centres_px[j]
            axis, ci, cj = (2, ui, uj) if abs(uj - ui) >= abs(vj - vi) else (0, vi, vj)
            lo, hi = (i, j) if ci <= cj else (j, i)
            split = math.floor(0.5 * (ci + cj)) + 1
            out[lo][axis + 1] = min(out[lo][axis + 1], split)
            out[hi][axis] = max(out[hi][axis], split)
            crowded[i] = crowded[j] = True
    return [tuple(b) for b in out], crowded  # type: ignore[misc]


# --- the bracket ----------------------------------------------------------------------------


def _slope(
    e_r: np.ndarray,
    var: np.ndarray,
    sat: np.ndarray,
    t: np.ndarray,
    ref: int,
    settings: SpotSettings,
) -> tuple[float, float, float, np.ndarray, list[str]]:
    """Slope of ΔE_r against Δt over the unsaturated t_n; (slope, sigma, rms, used, flags).

    ``e_r``, ``var``, ``sat``, ``t``: (M,); a bracket has a handful of frames, so this works
    on plain floats."""
    flags: list[str] = []
    times, levels, variances = t.tolist(), e_r.tolist(), var.tolist()
    saturated = sat.tolist()
    t_r, e_ref, var_r = times[ref], levels[ref], variances[ref]
    longer = [x > t_r for x in times]
    used = [a and not b for a, b in zip(longer, saturated, strict=True)]
    if any(a and b for a, b in zip(longer, saturated, strict=True)):
        flags.append("saturated")
    nan = float("nan")
    if saturated[ref]:
        flags += ["reference_saturated", "no_estimate"]
        return nan, nan, nan, np.zeros(len(times), dtype=bool), flags
    if not any(used):
        flags.append("no_estimate")
        return nan, nan, nan, np.array(used), flags
    index = [i for i, u in enumerate(used) if u]
    dt = [times[i] - t_r for i in index]
    de = [levels[i] - e_ref for i in index]
    # The t_n share the reference frame, so their ΔE_r noise is correlated through it.
    var_n = [variances[i] for i in index]
    slope, sigma, rms = slope_shared_reference(dt, de, var_n, var_r)
    if slope <= 0 or slope < settings.low_signal_snr * sigma:
        flags.append("low_signal")
    n = len(dt)
    if n >= 2:
        fitted_rms = abs(slope) * math.sqrt(sum(x * x for x in dt) / n)
        residuals = [y - slope * x for x, y in zip(dt, de, strict=True)]
        chi2 = _chi2_shared(residuals, var_n, var_r) / (n - 1)
        if rms > settings.inconsistent_rel * fitted_rms and chi2 > settings.inconsistent_chi2:
            flags.append("inconsistent")
    return slope, sigma, rms, np.array(used), flags


def _quantisation_variance(
    shape: tuple[int, ...], area: int, step: float, exclude_radius_px: float, subtract: bool
) -> tuple[float, float]:
    """Least variances of an E_r over an ROI of ``shape`` (…, h, w) and of its background
    level, as :func:`accumulated_irradiance` computes them, when the pixel scatter is only the
    quantisation of one grey level, ``step`` in linear units: ROI borders of equal grey levels
    do not mean an exact E_r. The background pixels are about those beyond
    ``exclude_radius_px`` of the centre."""
    n = shape[-2] * shape[-1]
    spread = step * step / 12
    inside = min(math.pi * exclude_radius_px**2, n - 1.0)
    background = n - inside
    if subtract:
        floor = spread * (inside + inside**2 / background) / area**2
    else:
        floor = spread * n / area**2
    return floor, spread / background


def _chi2_shared(res: Sequence[float], var_n: Sequence[float], var_r: float) -> float:
    """``r' C⁻¹ r`` for ``C = diag(var_n) + var_r`` (Sherman–Morrison), inf without noise."""
    pairs = list(zip(res, var_n, strict=True))
    if any(v <= 0 for _, v in pairs):
        return math.inf
    a = sum(r / v for r, v in pairs)
    return sum(r * r / v for r, v in pairs) - var_r * a * a / (
        1 + var_r * sum(1 / v for _, v in pairs)
    )


def _suggest(
    t: np.ndarray,
    ref: int,
    rates: list[float],
    saturation_linear: float,
    settings: SpotSettings,
) -> tuple[tuple[float, ...], str]:
    """Next bracket from each spot's peak linear rate (per second)."""
    keep = tuple(float(x) for x in t)
    if not rates or saturation_linear <= 0:
        return keep, ""
    longest = float(t.max())
    t_r = float(t[ref])
    t_bright = settings.headroom * saturation_linear / max(rates)
    target = longest
    reason = ""
    if longest > t_bright:
        target, reason = t_bright, "shorter"
    elif min(rates) * longest < settings.dim_fraction * saturation_linear:
        want = settings.target_fraction * saturation_linear / min(rates)
        target, reason = min(want, t_bright, settings.max_exposure_s), "longer"
    target = max(target, settings.min_tn_ratio * t_r)
    if abs(target / longest - 1) < settings.hysteresis:
        return keep, ""
    scale = (target - t_r) / (longest - t_r)
    out = np.where(t > t_r, t_r + (t - t_r) * scale, t)
    return tuple(float(x) for x in np.round(out, 7)), reason


def measure_bracket(
    frames: Sequence[np.ndarray],
    exposures_s: Sequence[float] | np.ndarray,
    response: InverseResponse,
    *,
    reference_exposure_s: float,
    roi_px: int = 100,
    max_spots: int = 16,
    min_signal: float = 0.03,
    subtract_background: bool = True,
    settings: SpotSettings | None = None,
    frame_times_s: Sequence[float] | np.ndarray | None = None,
) -> BracketSpots:
    """Find and measure every IRED spot in one exposure bracket.

    ``frames``: M ≥ 2 raw grey frames (H, W) of one static scene, all uint8 or all uint16 and
    of one size; ``exposures_s``: (M,) the exposures actually applied (s), one of them within
    10 % of ``reference_exposure_s`` (t_r). ``roi_px``: ROI side (px), also the nominal A =
    roi_px² of eq. 1. ``max_spots``: at most this many spots, the brightest. ``min_signal``:
    smallest peak above the background that counts as a spot, as a fraction of the grey-level
    full scale (the response's saturation level). ``subtract_background``: remove the
    background per pixel from E_r, taken from the ROI's pixels beyond roi_px/4 of the
    centroid; as the calibration did (``MeasureSettings.subtract_background``), since the k's
    hold the background when it was not removed. Either way each spot reports that
    background's level, whose slope against Δt (``border_slope``) shows ambient light that
    changed. ``frame_times_s``: (M,) each frame's mid-exposure time (s) relative to the
    instant the spots' positions are for (the bracket's timestamp); a moving IRED's
    centroid is then that instant's, from a straight line through the frames' centroids
    (None: the frames' weighted mean, which lies nearer the longer exposures).

    Spots are detected on the longest exposure (an IRED dark in that frame is not found).
    Outcomes: no spot gives an empty tuple; a spot whose ROI crosses the image edge is
    ``clipped`` (``border`` too when its centroid window is cut, and then it gives no
    distance); ROIs of nearby spots are shrunk at their midline and ``crowded``; a t_n whose
    ROI holds saturated pixels is left out of the slope and the spot flagged ``saturated``; a
    saturated reference gives ``reference_saturated``/``no_estimate``; E_r that is not linear
    in the exposure gives ``inconsistent``. Raises :class:`BracketError` for frames of
    different sizes or types, a wrong exposure count, or no reference frame.
    """
    s = settings or SpotSettings()
    t, ref = _check_bracket(frames, exposures_s, response, reference_exposure_s)
    times = None
    if frame_times_s is not None:
        times = np.asarray(frame_times_s, dtype=np.float64)
        if times.shape != t.shape or not np.all(np.isfinite(times)):
            raise BracketError(
                f"bracket: frame_times_s must be {t.size} finite times, got {frame_times_s!r}"
            )
    if roi_px < 4:
        raise BracketError(f"bracket: roi_px must be at least 4, got {roi_px}")
    detect = int(np.argmax(t))
    image = frames[detect]
    table = response.inverse
    full_scale = response.saturation_level
    bg_grey, noise_grey = background_level(image)
    threshold = bg_grey + max(s.noise_sigmas * noise_grey, min_signal * full_scale)
    bg_linear = float(table[min(round(bg_grey), table.size - 1)])
    peaks = find_peaks(image, table, threshold, bg_linear, max_spots, s)

    found: list[tuple[tuple[int, int], _Centroid, _Patch]] = []
    alone: list[_Alone | None] = []
    for peak in peaks:
        c, patch = _measure_centroid(frames, response, peak, detect, bg_linear, roi_px, s, times)
        alone.append(c.alone)
        if not math.isfinite(c.sigma_px):
            continue  # nothing in the window rises above its border's noise: not a spot
        if all(
            math.hypot(c.u_px - o.u_px, c.v_px - o.v_px) >= s.min_separation_px for _, o, _ in found
        ):
            found.append((peak, c, patch))

    shape = image.shape
    centres = [(c.u_px, c.v_px) for _, c, _ in found]
    placed = [roi_box(c.centre_px, roi_px, shape) for _, c, _ in found]
    boxes, crowded = separate_boxes(centres, [b for b, _ in placed])
    area = roi_px * roi_px
    exclude = roi_px / 4
    h, w = shape
    saturation_linear = float(table[max(response.saturation_level - 1, 0)])
    level = min(round(bg_grey), table.size - 2)
    step = float(table[level + 1] - table[level])
    spots: list[MeasuredSpot] = []
    rates: list[float] = []
    for (peak, c, patch), box, (_, clipped), shrunk in zip(
        found, boxes, placed, crowded, strict=True
    ):
        if not patch.holds(box):
            patch = _Patch.cut(frames, box)
        rois = roi_irradiance(
            patch.view(box),
            response,
            area_px=area,
            centre_px=(c.u_px - box[2], c.v_px - box[0]),
            exclude_radius_px=exclude,
            subtract_background=subtract_background,
        )
        e_r = rois.e_r
        shape_roi = (box[1] - box[0], box[3] - box[2])
        floor, border_floor = _quantisation_variance(
            shape_roi, area, step, exclude, subtract_background
        )
        var = np.maximum(rois.variance, floor)
        nsat = rois.saturated
        border = rois.border_level
        border_var = np.maximum(rois.border_variance, border_floor)
        slope, sigma, rms, used, flags = _slope(e_r, var, nsat > 0, t, ref, s)
        if clipped:
            flags.append("clipped")
        if shrunk:
            flags.append("crowded")
        r = c.radius_px
        if c.u_px - r < 0 or c.v_px - r < 0 or c.u_px + r > w - 1 or c.v_px + r > h - 1:
            flags.append("border")
        peaks_t = zip(c.peak_linear.tolist(), t.tolist(), c.window_saturated.tolist(), strict=True)
        unsaturated = [p / te for p, te, n in peaks_t if n == 0]
        rates.append(max(unsaturated) if unsaturated else saturation_linear / float(t.min()))
        spots.append(
            MeasuredSpot(
                u_px=c.u_px,
                v_px=c.v_px,
                sigma_px=c.sigma_px,
                box=box,
                e_r=e_r,
                e_r_variance=var,
                saturated_px=nsat,
                used=used,
                slope=slope,
                sigma_slope=sigma,
                slope_residual=rms,
                border_level=border,
                border_variance=border_var,
                exposures_s=t,
                reference_index=ref,
                peak_grey=int(image[peak[1], peak[0]]),
                flags=tuple(f for f in FLAGS if f in flags),
            )
        )
    suggested, reason = _suggest(t, ref, rates, saturation_linear, s)
    return BracketSpots(
        spots=tuple(spots),
        exposures_s=t,
        reference_index=ref,
        background_grey=bg_grey,
        noise_grey=noise_grey,
        threshold_grey=threshold,
        suggested_exposures_s=suggested,
        suggestion=reason,
        detection_index=detect,
        peaks=tuple(peaks),
        alone=tuple(alone),
    )


def spot_distance(
    spot: MeasuredSpot, model: DifferentialModel, current_ma: float, gain: float = 1.0
) -> DistanceEstimate:
    """Eq. 5 for a spot's slope at drive ``current_ma``; ``gain``: off-axis transmission V(θc)
    (× emitter pattern), 1 on axis. 0-d arrays; invalid (NaN) when the spot has no usable
    slope (a flag in :data:`NO_DISTANCE_FLAGS`)."""
    if any(f in spot.flags for f in NO_DISTANCE_FLAGS) or not math.isfinite(spot.slope):
        nan = np.array(np.nan)
        return DistanceEstimate(distance_m=nan, sigma_m=nan.copy(), valid=np.array(False))
    return model.distance_from_slope(
        spot.slope, current_ma, sigma_slope=spot.sigma_slope, gain=gain
    )


@dataclass(frozen=True)
class FrameCentroid:
    """One spot found in one frame alone: sub-pixel centroid (OpenCV convention) and its σ
    per axis (px), the brightest raw grey level, and the centroid window's half-size (px).
    ``sigma_px`` is the background-limited σ; ``shot_px2`` the centroid's variance per axis
    (px²) per linear unit of the sensor's shot-noise variance per unit of light, which grows
    as 1/light (see :class:`space.frame_noise.ShotNoise`, which learns that variance)."""

    u_px: float
    v_px: float
    sigma_px: float
    peak_grey: int
    radius_px: int
    shot_px2: float = 0.0


def measure_frame(
    frame: np.ndarray,
    response: InverseResponse,
    *,
    max_spots: int = 16,
    min_signal: float = 0.03,
    settings: SpotSettings | None = None,
    detected: BracketSpots | None = None,
) -> tuple[FrameCentroid, ...]:
    """Every spot of one raw grey frame (H, W), brightest first: detection and centroid as
    :func:`measure_bracket` does them on its longest exposure, without radiometry (a frame
    alone has no ΔE_r). ``min_signal``: as there, a fraction of full scale (scale it down
    for a short exposure). ``detected``: a bracket measured with this frame as its detection
    frame (the same ``max_spots``, ``min_signal`` and ``settings``); its background and peaks
    are then this frame's, and the frame is not searched again, nor are the centroids the
    bracket's windows measured on the way (``BracketSpots.alone``) measured again."""
    s = settings or SpotSettings()
    if not isinstance(frame, np.ndarray) or frame.ndim != 2 or frame.size == 0:
        raise BracketError(
            f"frame: expected a grey (H, W) array, got {getattr(frame, 'shape', '?')}"
        )
    table = response.inverse
    if detected is None:
        bg_grey, noise_grey = background_level(frame)
        threshold = bg_grey + max(
            s.noise_sigmas * noise_grey, min_signal * response.saturation_level
        )
        bg_linear = float(table[min(round(bg_grey), table.size - 1)])
        peaks = find_peaks(frame, table, threshold, bg_linear, max_spots, s)
    else:
        bg_linear = float(table[min(round(detected.background_grey), table.size - 1)])
        peaks = detected.peaks
    known = detected.alone if detected is not None else ()
    if len(known) != len(peaks):
        known = (None,) * len(peaks)
    found: list[FrameCentroid] = []
    for peak, alone in zip(peaks, known, strict=True):
        if alone is None:
            c, _ = _measure_centroid([frame], response, peak, 0, bg_linear, 4, s)
            alone = (c.u_px, c.v_px, c.sigma_px, c.radius_px, c.shot_px2)
        u, v, sigma, radius, shot = alone
        if not math.isfinite(sigma):
            continue
        if all(math.hypot(u - o.u_px, v - o.v_px) >= s.min_separation_px for o in found):
            found.append(FrameCentroid(u, v, sigma, int(frame[peak[1], peak[0]]), radius, shot))
    return tuple(found)
