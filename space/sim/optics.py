"""The main renderer's optics: projection, off-axis falloff, spot size and the spot's PSF.

- Projection: OpenCV pinhole + Brown–Conrady distortion (``cv2.projectPoints``), valid only
  inside the radius where the distortion polynomial still grows (beyond it, points would fold
  back into the image).
- Falloff: the aperture is foreshortened by ``cos θc``; a wide-angle pupil grows off axis; a
  stop in front of the pupil clips the beam (the overlap of two circles). For a point source
  at a known distance that is all of natural vignetting: the other cos³ of the cos⁴ law
  (distance to a flat scene, obliquity on the sensor) spread an extended scene's light, they
  do not remove a point's. The filter's off-axis shift is spectral and lives in
  :mod:`space.sim.ired`.
- Spot: thin-lens defocus blur circle (a pillbox) convolved with a Gaussian (aberrations,
  diffraction, the IRED's geometric image), plus a faint wide Gaussian halo (flare). The
  pillbox ⊗ Gaussian radial profile is exact (non-central χ² CDF) and integrated over pixel
  areas by supersampling; the halo is integrated exactly with erf differences.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy import special, stats

from space.sim.profiles import LensModel, SensorModel

SUPERSAMPLE = 7  # sub-pixel samples per axis for the spot core
CORE_SIGMAS = 6.0  # core extent beyond the blur circle, in Gaussian sigmas
HALO_SIGMAS = 5.0  # halo extent in halo sigmas


def camera_matrix(lens: LensModel, sensor: SensorModel) -> np.ndarray:
    """(3, 3) camera matrix in px."""
    fx = lens.focal_length_m / sensor.pixel_pitch_m
    cx = (sensor.width_px - 1) / 2 + lens.principal_offset_px[0]
    cy = (sensor.height_px - 1) / 2 + lens.principal_offset_px[1]
    return np.array([[fx, 0.0, cx], [0.0, fx * lens.aspect, cy], [0.0, 0.0, 1.0]])


def valid_radius(lens: LensModel) -> float:
    """Normalised undistorted radius up to which the radial distortion grows monotonically."""
    k1, k2, _, _, k3 = lens.distortion
    r = np.linspace(0.0, 4.0, 4001)
    slope = 1 + 3 * k1 * r**2 + 5 * k2 * r**4 + 7 * k3 * r**6
    bad = np.nonzero(slope <= 0.05)[0]
    return float(r[bad[0]]) if bad.size else float(r[-1])


def project(points_cam: np.ndarray, K: np.ndarray, lens: LensModel) -> np.ndarray:
    """(N, 3) camera-frame points (z > 0), m -> (N, 2) distorted pixels (u, v)."""
    pts = np.asarray(points_cam, dtype=np.float64).reshape(-1, 1, 3)
    zero = np.zeros(3)
    pixels, _ = cv2.projectPoints(pts, zero, zero, K, np.asarray(lens.distortion, float))
    return pixels.reshape(-1, 2)


def circle_overlap_fraction(r_pupil: float, r_stop: float, offset: float) -> float:
    """Fraction of a pupil circle inside a stop circle whose centre is ``offset`` away."""
    if offset <= abs(r_stop - r_pupil):
        return min(1.0, (r_stop / r_pupil) ** 2)
    if offset >= r_pupil + r_stop:
        return 0.0
    a = (offset**2 + r_pupil**2 - r_stop**2) / (2 * offset * r_pupil)
    b = (offset**2 + r_stop**2 - r_pupil**2) / (2 * offset * r_stop)
    area = (
        r_pupil**2 * math.acos(a)
        + r_stop**2 * math.acos(b)
        - 0.5
        * math.sqrt(
            (-offset + r_pupil + r_stop)
            * (offset + r_pupil - r_stop)
            * (offset - r_pupil + r_stop)
            * (offset + r_pupil + r_stop)
        )
    )
    return area / (math.pi * r_pupil**2)


def geometric_falloff(lens: LensModel, theta_c_rad: float) -> float:
    """Collected flux off axis relative to on axis, without the filter: cos θc, pupil, stop."""
    pupil = 1.0 + lens.pupil_growth * math.sin(theta_c_rad) ** 2
    stop = circle_overlap_fraction(
        lens.aperture_diameter_m / 2,
        lens.stop_radius_m,
        lens.stop_distance_m * math.tan(theta_c_rad),
    )
    return math.cos(theta_c_rad) * pupil * stop


def blur_diameter_px(lens: LensModel, sensor: SensorModel, depth_m: float) -> float:
    """Thin-lens defocus blur circle diameter (px) for a point at ``depth_m``."""
    f = lens.focal_length_m
    sensor_at = f * lens.focus_distance_m / (lens.focus_distance_m - f)
    image_at = f * depth_m / (depth_m - f)
    return lens.aperture_diameter_m * abs(image_at - sensor_at) / image_at / sensor.pixel_pitch_m


def spot_sigma_px(
    lens: LensModel,
    sensor: SensorModel,
    depth_m: float,
    field: float,
    wavelength_m: float,
    source_size_m: float,
) -> float:
    """Gaussian spread (px) of a spot: aberrations (growing with ``field`` = r / r_corner),
    diffraction (Airy core as a Gaussian) and the source's geometric image (a square die)."""
    f = lens.focal_length_m
    sensor_at = f * lens.focus_distance_m / (lens.focus_distance_m - f)
    working_n = sensor_at / lens.aperture_diameter_m
    diffraction = 0.42 * wavelength_m * working_n / sensor.pixel_pitch_m
    source = source_size_m * sensor_at / depth_m / math.sqrt(12) / sensor.pixel_pitch_m
    aberration2 = lens.aberration_sigma_px**2 + (lens.field_sigma_px * field**2) ** 2
    return math.sqrt(aberration2 + diffraction**2 + source**2)


def _core_profile(radius_px: float, sigma_px: float, r: np.ndarray) -> np.ndarray:
    """Radial density (per px²) of a pillbox of ``radius_px`` ⊗ Gaussian of ``sigma_px``."""
    if radius_px < 0.05 * sigma_px:
        return np.exp(-0.5 * (r / sigma_px) ** 2) / (2 * math.pi * sigma_px**2)
    inside = stats.ncx2.cdf((radius_px / sigma_px) ** 2, 2, (r / sigma_px) ** 2)
    return inside / (math.pi * radius_px**2)


def _pixel_gaussian(centre: float, sigma: float, first: int, count: int) -> np.ndarray:
    """(count,) Gaussian mass over pixels ``first .. first+count-1`` (edges at ±0.5)."""
    edges = (np.arange(first, first + count + 1) - 0.5 - centre) / (math.sqrt(2) * sigma)
    return 0.5 * np.diff(special.erf(edges))


def render_spot(
    u_px: float,
    v_px: float,
    blur_px: float,
    sigma_px: float,
    halo_fraction: float,
    halo_sigma_px: float,
    min_half_px: int = 0,
) -> tuple[int, int, np.ndarray]:
    """Pixel-integrated PSF around (u, v): returns ``(row0, col0, weights (h, w))``.

    ``weights`` sum to 1 over the plane (to ~1e-6 in the window): the core carries
    ``1 − halo_fraction``, the halo the rest. The window is square, at least
    ``min_half_px`` around the centre pixel; it may extend beyond the image.
    """
    radius = blur_px / 2
    core_half = math.ceil(radius + CORE_SIGMAS * sigma_px) + 1
    halo_half = math.ceil(HALO_SIGMAS * halo_sigma_px) + 1 if halo_fraction > 0 else 0
    half = max(core_half, halo_half, min_half_px)
    col_c, row_c = round(u_px), round(v_px)
    row0, col0 = row_c - half, col_c - half
    size = 2 * half + 1
    weights = np.zeros((size, size))
    if halo_fraction > 0:
        gy = _pixel_gaussian(v_px, halo_sigma_px, row0, size)
        gx = _pixel_gaussian(u_px, halo_sigma_px, col0, size)
        weights += halo_fraction * np.outer(gy, gx)
    # Core: radial profile tabulated finely, sampled at SUPERSAMPLE² points per pixel.
    n = 2 * core_half + 1
    offsets = (np.arange(SUPERSAMPLE) + 0.5) / SUPERSAMPLE - 0.5
    sub = (np.arange(-core_half, core_half + 1)[:, None] + offsets[None, :]).reshape(-1)
    dy = sub + (row_c - v_px)
    dx = sub + (col_c - u_px)
    r = np.hypot(dy[:, None], dx[None, :])
    table_r = np.linspace(0.0, float(r.max()) + 1.0, 4000)
    density = np.interp(r, table_r, _core_profile(radius, sigma_px, table_r))
    core = density.reshape(n, SUPERSAMPLE, n, SUPERSAMPLE).sum(axis=(1, 3))
    core *= (1.0 - halo_fraction) / core.sum()
    k = half - core_half
    weights[k : k + n, k : k + n] += core
    return row0, col0, weights
