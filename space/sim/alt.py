"""A second, independent IRED–camera renderer with the main renderer's capture API.

It exists so that nothing downstream can depend on constants or modelling choices of the main
renderer (:mod:`space.sim.camera`): it shares only the API types of :mod:`space.sim.scene`
and the constants of nature, and makes its own choices everywhere else:

- emitter: ABC recombination model (SRH, radiative, Auger) behind a leakage current, an
  exponential temperature law, a Gaussian-in-angle radiation pattern, a sech² spectrum;
- filter: Butterworth band-pass; optics: own Brown–Conrady projection in numpy (OpenCV's
  convention), blur circle from ``D·s·|1/z − 1/focus|``, smooth exponential vignetting;
- PSF: Monte Carlo photon positions (uniform disk ⊗ Gaussian, plus a halo with an
  exponential radial profile) binned to pixels; photon counts are Poisson by construction;
  the noise-free profile uses scrambled Sobol points instead;
- sensor: no fixed pattern, truncating (floor) ADC, Naka–Rushton output curve;
- fast path (``full_frame=False``): windows of at least 141 × 141 px get the full model, the
  rest comes from a Gaussian-approximated background tile at a random 2D offset.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy import constants, stats
from scipy.stats import qmc

from space.geometry import Intrinsics
from space.response import InverseResponse
from space.sim.alt_profiles import AltProfile, get_alt_profile
from space.sim.scene import (
    Emitter,
    EmitterTruth,
    SimFrame,
    check_ambient,
    check_emitters,
    check_exposure,
    check_pose,
    check_scene,
)

WINDOW_HALF_PX = 70
TILE_MARGIN_PX = 64
TILE_CACHE = 6  # background tiles kept, one per background level (exposure)
SOBOL_LOG2 = 18  # noise-free photon samples per spot: 2**18
HALO_CUT = 8.0  # halo photons beyond this many scale lengths are dropped (and renormalised)


def _distort(x: np.ndarray, y: np.ndarray, k: tuple[float, ...]) -> tuple[np.ndarray, ...]:
    k1, k2, p1, p2, k3 = k
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd


def _fold_radius(k: tuple[float, ...]) -> float:
    """Largest undistorted radius before the radial polynomial stops increasing."""
    r = np.linspace(1e-3, 4.0, 4000)
    rd = r * (1 + k[0] * r**2 + k[1] * r**4 + k[4] * r**6)
    falling = np.nonzero(np.diff(rd) <= 0)[0]
    return float(r[falling[0]]) if falling.size else float(r[-1])


def _carrier_density(i_active_ma: float, a: float, c: float) -> float:
    """Positive root of ``a n + n² + c n³ = i`` (Newton from above; the cubic is convex)."""
    if i_active_ma <= 0:
        return 0.0
    n = math.sqrt(i_active_ma) + 1.0
    for _ in range(60):
        value = a * n + n * n + c * n**3 - i_active_ma
        n_next = n - value / (a + 2 * n + 3 * c * n * n)
        if abs(n_next - n) < 1e-13 * max(n, 1.0):
            return n_next
        n = n_next
    return n


def _band_electrons_per_joule(p: AltProfile, junction_c: float, theta_rad: float) -> float:
    lam = np.linspace(p.led_peak_m - 150e-9, p.led_peak_m + 150e-9, 601)
    peak = p.led_peak_m + p.led_shift_m_per_k * (junction_c - 25.0)
    line = 1.0 / np.cosh((lam - peak) / p.led_width_m) ** 2
    centre = p.filter_centre_m * math.sqrt(1 - (math.sin(theta_rad) / p.filter_index) ** 2)
    passband = p.filter_peak / (
        1 + ((lam - centre) / p.filter_half_width_m) ** (2 * p.filter_order)
    )
    qe = np.maximum(p.qe_950 * (1 + p.qe_slope_per_m * (lam - 950e-9)), 0.0)
    energy = constants.h * constants.c / lam
    return float(np.sum(line * passband * qe / energy) / np.sum(line))


class AltSimCamera:
    """Second renderer; same constructor and capture API as :class:`space.sim.SimCamera`."""

    def __init__(
        self,
        profile: AltProfile | str,
        seed: int = 0,
        R_world_from_cam: np.ndarray | None = None,
        t_world_from_cam: np.ndarray | None = None,
        camera_id: str = "cam0",
    ) -> None:
        self.profile = get_alt_profile(profile) if isinstance(profile, str) else profile
        self.R_world_from_cam, self.t_world_from_cam = check_pose(
            np.eye(3) if R_world_from_cam is None else R_world_from_cam,
            np.zeros(3) if t_world_from_cam is None else t_world_from_cam,
        )
        self.camera_id = str(camera_id)
        self.seed = seed
        self._rng = np.random.default_rng([seed, 0xA17])
        p = self.profile
        self._f_px = p.focal_m / p.pitch_m
        self._cx = p.columns / 2 - 0.5 + p.centre_offset_px[0]
        self._cy = p.rows / 2 - 0.5 + p.centre_offset_px[1]
        self._fold = _fold_radius(p.distortion)
        self._out_max = 2**p.out_bits - 1
        self._adc_max = 2**p.adc_bits - 1
        x = np.arange(self._adc_max + 1) / self._adc_max
        curve = (1 + p.nr_k) * x**p.nr_exponent / (x**p.nr_exponent + p.nr_k)
        dtype = np.uint8 if p.out_bits <= 8 else np.uint16
        self._lut = np.floor(curve * self._out_max + 0.5).astype(dtype)
        self._tiles: dict[float, np.ndarray] = {}

    @property
    def true_intrinsics(self) -> Intrinsics:
        p = self.profile
        return Intrinsics(
            self._f_px, self._f_px, self._cx, self._cy, np.array(p.distortion), p.columns, p.rows
        )

    @property
    def full_well_e(self) -> float:
        return self.profile.saturation_e

    def true_inverse_response(self) -> InverseResponse:
        """Exact inverse of the output curve: level -> ADC code / ADC max (tests only)."""
        p = self.profile
        y = np.arange(self._out_max + 1) / self._out_max
        x = (y * p.nr_k / np.maximum(1 + p.nr_k - y, 1e-12)) ** (1 / p.nr_exponent)
        return InverseResponse(p.out_bits, np.maximum.accumulate(np.minimum(x, 1.0)))

    def applied_exposure_s(self, exposure_s: float) -> float:
        q = self.profile.exposure_quantum_s
        return max(math.floor(check_exposure(exposure_s) / q + 0.5), 1) * q

    def frame_time_s(self, exposure_s: float) -> float:
        return self.applied_exposure_s(exposure_s) + self.profile.frame_overhead_s

    def _integration_s(self, applied_s: float) -> float:
        return max(applied_s + self.profile.exposure_lag_s, 0.0)

    def prepare(self, exposures_s: Sequence[float], *, ambient_scale: float = 1.0) -> None:
        """Render the fast path's background tile of each exposure now, so that the first
        frames at them come at the camera's frame rate."""
        p = self.profile
        scale = check_ambient(ambient_scale)
        for exposure in exposures_s:
            integration = self._integration_s(self.applied_exposure_s(exposure))
            self._tile(integration * (p.dark_e_per_s + scale * p.ambient_e_per_s))

    # --- physics ---------------------------------------------------------------------------

    def _junction_c(self, emitter: Emitter, time_s: float) -> float:
        p = self.profile
        phases = 2 * math.pi * np.random.default_rng([emitter.drift_seed, 0xD41F7]).random(2)
        drift = sum(
            a * math.sin(2 * math.pi * time_s / period + phi)
            for a, period, phi in zip(p.drift_k, p.drift_period_s, phases, strict=True)
        )
        return 25.0 + p.heating_k_per_ma * emitter.current_ma + drift

    def _intensity_w_sr(self, emitter: Emitter, junction_c: float) -> float:
        p = self.profile
        n = _carrier_density(emitter.current_ma - p.leak_ma, p.srh_a, p.auger_c)
        return p.light_w_sr_per_n2 * n * n * math.exp(-(junction_c - 25.0) / p.char_temp_k)

    def _spot(self, emitter: Emitter, integration_s: float, time_s: float) -> EmitterTruth:
        p = self.profile
        rel = emitter.position_m - self.t_world_from_cam
        x, y, z = self.R_world_from_cam.T @ rel
        distance = math.sqrt(x * x + y * y + z * z)
        towards_cam = -rel / max(distance, 1e-12)
        cos_e = float(np.clip(np.dot(emitter.axis, towards_cam), -1, 1))
        theta_e, theta_c = math.acos(cos_e), math.acos(max(min(z / distance, 1.0), -1.0))
        junction = self._junction_c(emitter, time_s)
        intensity = self._intensity_w_sr(emitter, junction)
        pixel = np.full(2, np.nan)
        flux = falloff = electrons = blur = 0.0
        if z > p.focal_m and math.hypot(x, y) / z < self._fold:
            xd, yd = _distort(np.array(x / z), np.array(y / z), p.distortion)
            pixel = np.array([self._f_px * xd + self._cx, self._f_px * yd + self._cy])
            pattern = math.exp(-math.log(2) * (theta_e / p.half_angle_rad) ** 2)
            pattern = pattern if (emitter.on and cos_e > 0) else 0.0
            area = math.pi * p.aperture_m**2 / 4
            flux = intensity * pattern * area * math.cos(theta_c) / distance**2
            mech = math.exp(-((math.tan(theta_c) / p.vignetting_tan) ** p.vignetting_power))
            band = _band_electrons_per_joule(p, junction, theta_c)
            falloff = math.cos(theta_c) * mech * band / _band_electrons_per_joule(p, junction, 0)
            electrons = flux * mech * p.lens_transmission * band * integration_s
            s = 1 / (1 / p.focal_m - 1 / p.focus_m)
            blur = p.aperture_m * s * abs(1 / z - 1 / p.focus_m) / p.pitch_m
        inside = bool(0 <= pixel[0] + 0.5 < p.columns and 0 <= pixel[1] + 0.5 < p.rows)
        return EmitterTruth(
            pixel_px=pixel,
            in_image=inside,
            on=emitter.on,
            distance_m=distance,
            depth_m=float(z),
            theta_c_rad=theta_c,
            theta_e_rad=theta_e,
            junction_temp_c=junction,
            intensity_w_sr=intensity,
            flux_w=flux,
            falloff=falloff,
            electrons=electrons,
            blur_diameter_px=blur,
            sigma_px=p.blur_sigma_px,
        )

    def _photons(self, truth: EmitterTruth) -> tuple[np.ndarray, np.ndarray, float]:
        """Photon positions (x, y) px of one spot and the electrons each stands for."""
        p = self.profile
        radius = truth.blur_diameter_px / 2
        if p.photon_noise:
            count = int(self._rng.poisson(truth.electrons))
            halo = int(self._rng.binomial(count, p.halo_share))
            u01 = self._rng.random((2, count - halo), dtype=np.float32)
            r = np.float32(radius) * np.sqrt(u01[0])
            a = np.float32(2 * math.pi) * u01[1]
            gauss = self._rng.standard_normal((count - halo, 2), dtype=np.float32)
            core = np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
            core += np.float32(p.blur_sigma_px) * gauss
            hr = self._rng.gamma(2.0, p.halo_scale_px, halo).astype(np.float32)
            ha = self._rng.random(halo, dtype=np.float32) * np.float32(2 * math.pi)
            weight = 1.0
        else:
            total = 2**SOBOL_LOG2
            halo = round(total * p.halo_share)
            seed = int(self._rng.integers(2**31))
            uc = qmc.Sobol(4, seed=seed).random_base2(SOBOL_LOG2)[: total - halo]
            uh = qmc.Sobol(2, seed=seed + 1).random_base2(SOBOL_LOG2)[:halo]
            r = radius * np.sqrt(uc[:, 0])
            disk = np.stack(
                [r * np.cos(2 * math.pi * uc[:, 1]), r * np.sin(2 * math.pi * uc[:, 1])]
            )
            gauss = stats.norm.ppf(np.clip(uc[:, 2:], 1e-12, 1 - 1e-12))
            core = disk.T + p.blur_sigma_px * gauss
            hr = stats.gamma.ppf(np.clip(uh[:, 0], 1e-12, 1 - 1e-12), 2) * p.halo_scale_px
            ha = 2 * math.pi * uh[:, 1]
            weight = truth.electrons / total
        keep = hr < HALO_CUT * p.halo_scale_px
        hr, ha = hr[keep], ha[keep]
        u, v = truth.pixel_px
        xs = np.concatenate([core[:, 0], hr * np.cos(ha)]) + u
        ys = np.concatenate([core[:, 1], hr * np.sin(ha)]) + v
        return xs, ys, weight

    def _bin(self, spots: list, r0: int, c0: int, h: int, w: int) -> np.ndarray:
        counts = np.zeros(h * w)
        for xs, ys, ws in spots:
            col = np.floor(xs + np.float32(0.5 - c0)).astype(np.int64)
            row = np.floor(ys + np.float32(0.5 - r0)).astype(np.int64)
            keep = (col >= 0) & (col < w) & (row >= 0) & (row < h)
            counts += ws * np.bincount(row[keep] * w + col[keep], minlength=h * w)
        return counts.reshape(h, w)

    def _read_out(self, signal_e: np.ndarray, background_e: float | np.ndarray) -> np.ndarray:
        """Signal electrons (counts, or means when noise-free) plus background -> ADC codes."""
        p = self.profile
        if p.photon_noise:
            bg = self._rng.poisson(np.broadcast_to(background_e, signal_e.shape))
        else:
            bg = np.broadcast_to(background_e, signal_e.shape)
        charge = np.minimum(signal_e + bg, p.saturation_e)
        if p.read_sigma_e > 0:
            charge = charge + self._rng.normal(0.0, p.read_sigma_e, charge.shape)
        dn = np.floor(charge / p.electrons_per_dn + p.offset_dn)
        return np.clip(dn, 0, self._adc_max).astype(np.uint16)

    def _tile(self, background_e: float) -> np.ndarray:
        if background_e not in self._tiles:
            p = self.profile
            shape = (p.rows + TILE_MARGIN_PX, p.columns + TILE_MARGIN_PX)
            sigma = math.sqrt(background_e * p.photon_noise + p.read_sigma_e**2)
            charge = background_e + sigma * self._rng.standard_normal(shape, dtype=np.float32)
            dn = np.clip(np.floor(charge / p.electrons_per_dn + p.offset_dn), 0, self._adc_max)
            if len(self._tiles) >= TILE_CACHE:
                self._tiles.pop(next(iter(self._tiles)))
            self._tiles[background_e] = self._lut[dn.astype(np.uint16)]
        return self._tiles[background_e]

    # --- capture ---------------------------------------------------------------------------

    def capture(
        self,
        emitters: Sequence[Emitter],
        exposure_s: float,
        timestamp_ns: int = 0,
        *,
        full_frame: bool = True,
        ambient_scale: float = 1.0,
    ) -> SimFrame:
        p = self.profile
        applied = self.applied_exposure_s(exposure_s)
        integration = self._integration_s(applied)
        scale = check_ambient(ambient_scale)
        background = integration * (p.dark_e_per_s + scale * p.ambient_e_per_s)
        truths = [self._spot(e, integration, timestamp_ns * 1e-9) for e in check_emitters(emitters)]
        reach = WINDOW_HALF_PX + HALO_CUT * p.halo_scale_px
        lit = [
            t
            for t in truths
            if t.electrons > 0
            and -reach < t.pixel_px[0] < p.columns + reach
            and -reach < t.pixel_px[1] < p.rows + reach
        ]
        photons = [self._photons(t) for t in lit]
        raw = None
        if full_frame:
            raw = self._read_out(self._bin(photons, 0, 0, p.rows, p.columns), background)
            image = self._lut[raw]
        else:
            tile = self._tile(background)
            dr, dc = self._rng.integers(0, TILE_MARGIN_PX + 1, 2)
            image = tile[dr : dr + p.rows, dc : dc + p.columns].copy()
            for t in lit:
                half = max(
                    WINDOW_HALF_PX,
                    math.ceil(
                        t.blur_diameter_px / 2 + 5 * p.blur_sigma_px + HALO_CUT * p.halo_scale_px
                    ),
                )
                cu, cv = round(t.pixel_px[0]), round(t.pixel_px[1])
                r0, r1 = max(cv - half, 0), min(cv + half + 1, p.rows)
                c0, c1 = max(cu - half, 0), min(cu + half + 1, p.columns)
                if r0 < r1 and c0 < c1:
                    counts = self._bin(photons, r0, c0, r1 - r0, c1 - c0)
                    image[r0:r1, c0:c1] = self._lut[self._read_out(counts, background)]
        return SimFrame(
            image=image,
            exposure_s=applied,
            timestamp_ns=int(timestamp_ns),
            camera_id=self.camera_id,
            truth=tuple(truths),
            true_integration_s=integration,
            background_e=background,
            raw_dn=raw,
        )

    def capture_scene(
        self,
        signal_e_per_s: np.ndarray,
        exposure_s: float,
        timestamp_ns: int = 0,
        *,
        ambient_scale: float = 1.0,
    ) -> SimFrame:
        p = self.profile
        signal = check_scene(signal_e_per_s, (p.rows, p.columns))
        scale = check_ambient(ambient_scale)
        applied = self.applied_exposure_s(exposure_s)
        integration = self._integration_s(applied)
        background = integration * (p.dark_e_per_s + scale * p.ambient_e_per_s)
        mean = signal * integration
        light = self._rng.poisson(mean) if p.photon_noise else mean
        raw = self._read_out(light, background)
        return SimFrame(
            image=self._lut[raw],
            exposure_s=applied,
            timestamp_ns=int(timestamp_ns),
            camera_id=self.camera_id,
            truth=(),
            true_integration_s=integration,
            background_e=background,
            raw_dn=raw,
        )
