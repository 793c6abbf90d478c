"""``space bench camera``: the camera node's spot measurement, timed against a baseline.

One bracket of four 1280×1024 8-bit frames (t_r = 2 ms, t_n = 9, 10, 11 ms) with three IRED
spots is rendered by a small physical sensor model (:class:`SyntheticCamera`: Gaussian PSF with
a halo integrated over pixel areas, dark current and ambient, Poisson shot noise, read noise,
full well, black level, a nonlinear response, quantisation). The inverse response the
estimator uses is estimated from a rendered exposure stack of another scene with another seed
(:func:`space.calibration.response.estimate_inverse_response`); the renderer's curve is never read.

Timed on one core (``cv2.setNumThreads(1)``), medians over many repetitions:
- :func:`space.spots.measure_bracket` on the bracket;
- a straightforward baseline in the same run: linearise each whole frame with the table,
  threshold, ``cv2.connectedComponentsWithStats``, full-ROI means per frame, slope;
- one pass over one frame (``frame.copy()``), the floor to approach.

Also the centroid error on many rendered unsaturated spots with noise, against their truth.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.special import erf

from space.radiometry import roi_box, slope_through_origin
from space.response import InverseResponse
from space.spots import measure_bracket

BRACKET_S = (0.002, 0.009, 0.010, 0.011)
REFERENCE_S = 0.002
BASELINE_EVERY = 10


@dataclass(frozen=True)
class SyntheticSpot:
    """An IRED's image: centre (px, OpenCV convention), electrons per second collected over
    the whole PSF, Gaussian core ``sigma_px`` and a wider halo (3 σ) with ``halo_fraction`` of
    the light, as defocus and lens scatter give."""

    u_px: float
    v_px: float
    flux_e_per_s: float
    sigma_px: float = 1.5
    halo_fraction: float = 0.1


@dataclass(frozen=True)
class SyntheticCamera:
    """A grey camera: ``bits`` per pixel (uint8 up to 8, else uint16), full well and read
    noise (electrons), dark current plus ambient (electrons per pixel per second), black level
    (fraction of full scale) and a saturating exponential response of shape ``curve``."""

    width_px: int = 1280
    height_px: int = 1024
    bits: int = 8
    full_well_e: float = 12000.0
    read_noise_e: float = 8.0
    background_e_per_s: float = 4000.0
    black_level: float = 0.02
    curve: float = 1.8

    @property
    def dtype(self) -> type[np.integer]:
        return np.uint8 if self.bits <= 8 else np.uint16

    def expected_e(
        self, spots: Sequence[SyntheticSpot], exposure_s: float, scene_e_per_s=None
    ) -> np.ndarray:
        """Mean electrons per pixel (H, W) for one exposure; ``scene_e_per_s``: optional (H, W)."""
        h, w = self.height_px, self.width_px
        lam = np.full((h, w), self.background_e_per_s * exposure_s)
        if scene_e_per_s is not None:
            lam += np.asarray(scene_e_per_s, dtype=np.float64) * exposure_s
        for spot in spots:
            _add_spot(lam, spot, exposure_s)
        return lam

    def capture(
        self,
        spots: Sequence[SyntheticSpot],
        exposure_s: float,
        rng: np.random.Generator,
        scene_e_per_s=None,
    ) -> np.ndarray:
        """One frame (H, W) of ``dtype`` with shot and read noise."""
        lam = self.expected_e(spots, exposure_s, scene_e_per_s)
        electrons = rng.poisson(lam).astype(np.float64)
        electrons += rng.normal(0.0, self.read_noise_e, electrons.shape)
        x = self.black_level + (1 - self.black_level) * electrons / self.full_well_e
        x = np.clip(x, 0.0, 1.0)
        y = (1 - np.exp(-self.curve * x)) / (1 - math.exp(-self.curve))
        return np.rint(y * (2**self.bits - 1)).astype(self.dtype)

    def bracket(
        self,
        spots: Sequence[SyntheticSpot],
        exposures_s: Sequence[float],
        rng: np.random.Generator,
        lit: np.ndarray | None = None,
    ) -> list[np.ndarray]:
        """Frames of one bracket; ``lit``: optional (M, K) bool, spot k on in frame m."""
        out = []
        for m, t in enumerate(exposures_s):
            on = [s for k, s in enumerate(spots) if lit is None or lit[m, k]]
            out.append(self.capture(on, t, rng))
        return out


def _pixel_profile(centre: float, sigma: float, n: int, start: int) -> np.ndarray:
    edges = np.arange(start, start + n + 1, dtype=np.float64) - 0.5
    c = 0.5 * (1 + erf((edges - centre) / (math.sqrt(2) * sigma)))
    return np.diff(c)


def _add_spot(lam: np.ndarray, spot: SyntheticSpot, exposure_s: float) -> None:
    """Add a spot's PSF, integrated over each pixel's area, to ``lam`` (electrons)."""
    h, w = lam.shape
    reach = math.ceil(6 * 3 * spot.sigma_px) + 2
    r0, r1 = max(math.floor(spot.v_px) - reach, 0), min(math.floor(spot.v_px) + reach + 1, h)
    c0, c1 = max(math.floor(spot.u_px) - reach, 0), min(math.floor(spot.u_px) + reach + 1, w)
    if r1 <= r0 or c1 <= c0:
        return
    total = spot.flux_e_per_s * exposure_s
    for fraction, sigma in (
        (1 - spot.halo_fraction, spot.sigma_px),
        (spot.halo_fraction, 3 * spot.sigma_px),
    ):
        py = _pixel_profile(spot.v_px, sigma, r1 - r0, r0)
        px = _pixel_profile(spot.u_px, sigma, c1 - c0, c0)
        lam[r0:r1, c0:c1] += total * fraction * np.outer(py, px)


def estimate_response(
    camera: SyntheticCamera, seed: int, max_samples: int = 20_000
) -> InverseResponse:
    """Inverse response from a rendered exposure stack of a smooth ramp scene (own seed);
    ``max_samples`` pixel locations are fitted (fewer: faster, slightly less linear)."""
    from space.calibration.response import estimate_inverse_response

    small = SyntheticCamera(**{**camera.__dict__, "width_px": 128, "height_px": 96})
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0 : small.height_px, 0 : small.width_px]
    ramp = 0.05 + 0.95 * (xx + small.width_px * yy) / (small.width_px * small.height_px)
    scene = ramp * small.full_well_e / 0.004
    exposures = np.geomspace(0.0002, 0.02, 14)
    images = [small.capture([], float(t), rng, scene) for t in exposures]
    return estimate_inverse_response(images, exposures, seed=seed, max_samples=max_samples).response


def bench_spots(camera: SyntheticCamera, rng: np.random.Generator) -> list[SyntheticSpot]:
    """Three spots of different sizes and brightness, unsaturated at 11 ms."""
    w, h = camera.width_px, camera.height_px
    specs = ((0.23, 0.31, 1.2, 0.55), (0.61, 0.72, 2.0, 0.7), (0.82, 0.2, 3.0, 0.4))
    out = []
    for fu, fv, sigma, peak_fraction in specs:
        core = 1 / (2 * math.pi * sigma**2)
        flux = peak_fraction * camera.full_well_e / (0.011 * 0.9 * core)
        u, v = fu * w + rng.uniform(-0.5, 0.5), fv * h + rng.uniform(-0.5, 0.5)
        out.append(SyntheticSpot(u, v, flux, sigma))
    return out


# --- the baseline ---------------------------------------------------------------------------


def baseline_bracket(
    frames: Sequence[np.ndarray],
    exposures_s: Sequence[float],
    response: InverseResponse,
    *,
    reference_exposure_s: float = REFERENCE_S,
    roi_px: int = 100,
    threshold_sigmas: float = 6.0,
) -> list[tuple[float, float, float]]:
    """The straightforward way: (u, v, slope) per spot, brightest-area first."""
    t = np.asarray(exposures_s, dtype=np.float64)
    ref = int(np.argmin(np.abs(t - reference_exposure_s)))
    linear = [response.linearise(f) for f in frames]
    longest = linear[int(np.argmax(t))]
    level = float(longest.mean() + threshold_sigmas * longest.std())
    mask = (longest > level).astype(np.uint8)
    n, _, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8)
    out = []
    for i in range(1, n):
        if stats[i, cv2.CC_STAT_AREA] < 2:
            continue
        u, v = (float(x) for x in centroids[i])
        (r0, r1, c0, c1), _ = roi_box((u, v), roi_px, longest.shape)
        e_r = np.array([float(lin[r0:r1, c0:c1].mean()) for lin in linear])
        longer = t > t[ref]
        slope, _, _ = slope_through_origin(t[longer] - t[ref], e_r[longer] - e_r[ref])
        out.append((u, v, slope))
    return out


# --- timing and accuracy --------------------------------------------------------------------


def _times_ms(
    fns: Sequence[Callable[[], object]], repeats: int, every: Sequence[int]
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Wall and thread-CPU times (ms) of interleaved calls: ``fns[k]`` runs on every
    ``every[k]``-th of ``repeats`` rounds, so that all see the same machine load. One warm-up
    call each. CPU time leaves out the time the thread waited for a core."""
    for fn in fns:
        fn()
    wall: list[list[float]] = [[] for _ in fns]
    cpu: list[list[float]] = [[] for _ in fns]
    for i in range(repeats):
        for k, fn in enumerate(fns):
            if i % every[k] == 0:
                start, start_cpu = time.perf_counter(), time.thread_time()
                fn()
                cpu[k].append(time.thread_time() - start_cpu)
                wall[k].append(time.perf_counter() - start)
    return [(1e3 * np.array(w), 1e3 * np.array(c)) for w, c in zip(wall, cpu, strict=True)]


def centroid_errors(
    camera: SyntheticCamera,
    response: InverseResponse,
    rng: np.random.Generator,
    brackets: int = 60,
    sigmas_px: tuple[float, float] = (1.0, 3.0),
) -> tuple[np.ndarray, np.ndarray]:
    """Centroid errors (K, 2) in px and reported ``sigma_px`` (K,) of single unsaturated
    spots at random sub-pixel positions, sizes and brightness, one bracket each."""
    errors, sigmas = [], []
    for _ in range(brackets):
        sigma = rng.uniform(*sigmas_px)
        core = 1 / (2 * math.pi * sigma**2)
        peak = rng.uniform(0.2, 0.7)
        flux = peak * camera.full_well_e / (0.011 * 0.9 * core)
        u = camera.width_px / 2 + rng.uniform(-4, 4)
        v = camera.height_px / 2 + rng.uniform(-4, 4)
        frames = camera.bracket([SyntheticSpot(u, v, flux, sigma)], BRACKET_S, rng)
        found = measure_bracket(frames, BRACKET_S, response, reference_exposure_s=REFERENCE_S)
        if len(found.spots) != 1:
            raise RuntimeError(f"centroid bench: {len(found.spots)} spots found, 1 rendered")
        s = found.spots[0]
        errors.append((s.u_px - u, s.v_px - v))
        sigmas.append(s.sigma_px)
    return np.array(errors), np.array(sigmas)


def run_camera_bench(
    *,
    seed: int = 7,
    repeats: int = 300,
    centroid_brackets: int = 60,
    threads: int = 1,
    response_samples: int = 20_000,
) -> dict:
    """Time :func:`measure_bracket` and the baseline on one rendered bracket; centroid RMS.

    Returns the JSON-ready figures: ``ms_per_bracket``, ``baseline_ms_per_bracket``,
    ``speedup``, ``read_frame_ms`` (medians over ``repeats`` interleaved rounds; the baseline
    runs in every ``BASELINE_EVERY``-th round), ``ms_per_bracket_p10`` (10th percentile: the
    cost when nothing else competes for the machine), ``cpu_ms_per_bracket``,
    ``baseline_cpu_ms_per_bracket`` and ``cpu_speedup`` (thread CPU time, which time spent
    waiting for a core on a busy machine does not inflate), spot counts, and the centroid RMS error
    (px per axis) with the median reported ``sigma_px`` over ``centroid_brackets`` spots.
    ``response_samples``: pixel locations of the response calibration.
    """
    previous = cv2.getNumThreads()
    cv2.setNumThreads(threads)
    try:
        camera = SyntheticCamera()
        response = estimate_response(camera, seed + 1000, response_samples)
        rng = np.random.default_rng(seed)
        truth = bench_spots(camera, rng)
        frames = camera.bracket(truth, BRACKET_S, rng)

        def ours():
            return measure_bracket(frames, BRACKET_S, response, reference_exposure_s=REFERENCE_S)

        def baseline():
            return baseline_bracket(frames, BRACKET_S, response)

        found, base = ours(), baseline()
        (ours_ms, ours_cpu), (base_all, base_cpu), (read_all, _) = _times_ms(
            (ours, baseline, frames[0].copy), repeats, (1, BASELINE_EVERY, 1)
        )
        ms, base_ms, read_ms = (float(np.median(x)) for x in (ours_ms, base_all, read_all))
        cpu_ms, base_cpu_ms = float(np.median(ours_cpu)), float(np.median(base_cpu))
        matched = [
            min(math.hypot(s.u_px - p.u_px, s.v_px - p.v_px) for s in found.spots) for p in truth
        ]
        small = SyntheticCamera(width_px=160, height_px=160)
        errors, sigmas = centroid_errors(small, response, rng, centroid_brackets)
    finally:
        cv2.setNumThreads(previous)
    rms = float(np.sqrt(np.mean(np.sum(errors**2, axis=1) / 2)))
    return {
        "frames": f"{len(frames)} x {camera.width_px}x{camera.height_px} {frames[0].dtype}",
        "exposures_s": list(BRACKET_S),
        "threads": threads,
        "repeats": repeats,
        "spots_rendered": len(truth),
        "spots_found": len(found.spots),
        "baseline_spots_found": len(base),
        "max_position_error_px": float(max(matched)) if found.spots else None,
        "ms_per_bracket": ms,
        "ms_per_bracket_p10": float(np.percentile(ours_ms, 10)),
        "cpu_ms_per_bracket": cpu_ms,
        "baseline_cpu_ms_per_bracket": base_cpu_ms,
        "cpu_speedup": base_cpu_ms / cpu_ms,
        "baseline_ms_per_bracket": base_ms,
        "speedup": base_ms / ms,
        "read_frame_ms": read_ms,
        "centroid_rms_px": rms,
        "centroid_max_px": float(np.max(np.abs(errors))),
        "centroid_median_sigma_px": float(np.median(sigmas)),
        "centroid_spots": int(errors.shape[0]),
        "targets": {"ms_per_bracket": 1.5, "speedup": 10.0, "centroid_rms_px": 0.05},
    }


def format_camera_bench(result: dict) -> str:
    """Human-readable lines for :func:`run_camera_bench`'s result."""
    return "\n".join(
        [
            f"bracket: {result['frames']}, exposures "
            f"{', '.join(f'{t * 1e3:g}' for t in result['exposures_s'])} ms, "
            f"{result['threads']} thread(s), median of {result['repeats']}",
            f"spots: {result['spots_found']} found of {result['spots_rendered']} rendered "
            f"(baseline {result['baseline_spots_found']}), worst position error "
            f"{result['max_position_error_px']:.3f} px",
            f"measure_bracket: {result['ms_per_bracket']:.3f} ms per bracket "
            f"(10th percentile {result['ms_per_bracket_p10']:.3f}; "
            f"target <= {result['targets']['ms_per_bracket']})",
            f"baseline:        {result['baseline_ms_per_bracket']:.3f} ms per bracket",
            f"thread CPU time: {result['cpu_ms_per_bracket']:.3f} ms vs baseline "
            f"{result['baseline_cpu_ms_per_bracket']:.3f} ms ({result['cpu_speedup']:.1f}x)",
            f"speedup:         {result['speedup']:.1f}x "
            f"(target >= {result['targets']['speedup']:g})",
            f"read one frame:  {result['read_frame_ms']:.3f} ms (the floor)",
            f"centroid: {result['centroid_rms_px']:.4f} px RMS per axis over "
            f"{result['centroid_spots']} unsaturated spots with noise, max "
            f"{result['centroid_max_px']:.4f} px, median reported sigma "
            f"{result['centroid_median_sigma_px']:.4f} px "
            f"(target <= {result['targets']['centroid_rms_px']})",
        ]
    )
