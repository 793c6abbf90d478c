"""Parameter sets of the second renderer (:mod:`space.sim.alt`).

Chosen independently of :mod:`space.sim.profiles`: another sensor (gain, black level, full
well, dark current, exposure lag), another lens, another output-curve family, another emitter
law. Same names as the main renderer's profiles so sessions can pick either:

- ``paper``: the paper's bench seen by a different 1280×1024 camera and IRED;
- ``noise_free``: the same without noise, drift or emitter curvature, 16-bit output;
- ``room``: a different wide-angle room camera.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from space.errors import ConfigError


@dataclass(frozen=True)
class AltProfile:
    """Flat parameter set of the second renderer; SI units, unit in every name.

    Emitter (ABC recombination): the current past a leakage path, ``i − leak``, sets the
    carrier density ``n`` through ``i − leak = a·n + n² + c·n³`` (mA); light is
    ``light_w_sr_per_n2 · n²``, times ``exp(−ΔT / char_temp_k)`` for junction heating and
    drift; pattern ``exp(−ln 2 · (θ/half_angle)²)``.
    Optics: blur circle ``D·s·|1/z − 1/focus|``, Gaussian ``blur_sigma_px``, a halo with an
    exponential radial profile; falloff ``cos θ · exp(−(tan θ / vignetting_tan)^power)``.
    Sensor: Poisson photons and background, Gaussian read noise, ADC ``floor``.
    Output: ``y = (1 + k) x^n / (x^n + k)`` (Naka–Rushton family).
    """

    name: str
    columns: int
    rows: int
    pitch_m: float
    # emitter
    leak_ma: float
    srh_a: float
    auger_c: float
    light_w_sr_per_n2: float
    heating_k_per_ma: float
    char_temp_k: float
    drift_k: tuple[float, float]
    drift_period_s: tuple[float, float]
    half_angle_rad: float
    led_peak_m: float
    led_width_m: float
    led_shift_m_per_k: float
    # filter and optics
    filter_centre_m: float
    filter_half_width_m: float
    filter_order: int
    filter_peak: float
    filter_index: float
    focal_m: float
    aperture_m: float
    focus_m: float
    lens_transmission: float
    distortion: tuple[float, float, float, float, float]
    centre_offset_px: tuple[float, float]
    blur_sigma_px: float
    halo_share: float
    halo_scale_px: float
    vignetting_tan: float
    vignetting_power: float
    # sensor
    qe_950: float
    qe_slope_per_m: float
    saturation_e: float
    read_sigma_e: float
    dark_e_per_s: float
    ambient_e_per_s: float
    adc_bits: int
    electrons_per_dn: float
    offset_dn: float
    exposure_quantum_s: float
    exposure_lag_s: float
    frame_overhead_s: float
    photon_noise: bool
    # output curve
    out_bits: int
    nr_exponent: float
    nr_k: float


_PAPER = AltProfile(
    name="paper",
    columns=1280,
    rows=1024,
    pitch_m=5.2e-6,
    leak_ma=0.25,
    srh_a=0.4,
    auger_c=2e-4,
    light_w_sr_per_n2=8.3e-6,
    heating_k_per_ma=0.55,
    char_temp_k=140.0,
    drift_k=(0.15, 0.1),
    drift_period_s=(700.0, 2900.0),
    half_angle_rad=math.radians(60.0),
    led_peak_m=948e-9,
    led_width_m=24e-9,
    led_shift_m_per_k=0.25e-9,
    filter_centre_m=951e-9,
    filter_half_width_m=20e-9,
    filter_order=4,
    filter_peak=0.6,
    filter_index=1.8,
    focal_m=16e-3,
    aperture_m=16e-3 / 1.2,
    focus_m=25.0,
    lens_transmission=0.82,
    distortion=(-0.11, 0.05, -2e-4, 1e-4, 0.01),
    centre_offset_px=(-4.5, 3.0),
    blur_sigma_px=0.9,
    halo_share=0.03,
    halo_scale_px=6.0,
    vignetting_tan=0.45,
    vignetting_power=4.0,
    qe_950=0.09,
    qe_slope_per_m=-0.012e9,
    saturation_e=13_500.0,
    read_sigma_e=6.5,
    dark_e_per_s=90.0,
    ambient_e_per_s=180.0,
    adc_bits=12,
    electrons_per_dn=13_500.0 / (4095 - 20 + 8),
    offset_dn=20.0,
    exposure_quantum_s=2e-6,
    exposure_lag_s=-9e-6,
    frame_overhead_s=21e-3,
    photon_noise=True,
    out_bits=8,
    nr_exponent=0.85,
    nr_k=0.8,
)

_NOISE_FREE = replace(
    _PAPER,
    name="noise_free",
    srh_a=0.0,
    auger_c=0.0,
    heating_k_per_ma=0.0,
    drift_k=(0.0, 0.0),
    read_sigma_e=0.0,
    adc_bits=16,
    electrons_per_dn=13_500.0 / (65535 - 320 + 128),
    offset_dn=320.0,
    photon_noise=False,
    out_bits=16,
)

_ROOM = replace(
    _PAPER,
    name="room",
    pitch_m=5.0e-6,
    filter_centre_m=940e-9,
    filter_half_width_m=40e-9,
    filter_order=3,
    filter_peak=0.85,
    filter_index=3.0,
    focal_m=4.5e-3,
    aperture_m=4.5e-3 / 2.6,
    focus_m=3.0,
    lens_transmission=0.9,
    distortion=(-0.27, 0.07, -3e-4, 2e-4, -0.008),
    centre_offset_px=(6.0, -3.5),
    blur_sigma_px=0.85,
    halo_share=0.025,
    halo_scale_px=5.0,
    vignetting_tan=1.25,
    vignetting_power=3.0,
    qe_950=0.3,
    saturation_e=11_000.0,
    read_sigma_e=5.5,
    ambient_e_per_s=1200.0,
    electrons_per_dn=11_000.0 / (4095 - 28 + 8),
    offset_dn=28.0,
    nr_exponent=0.8,
    nr_k=0.7,
)

ALT_PROFILES: dict[str, AltProfile] = {p.name: p for p in (_PAPER, _NOISE_FREE, _ROOM)}


def get_alt_profile(name: str) -> AltProfile:
    """The second renderer's named profile; ConfigError if unknown."""
    try:
        return ALT_PROFILES[name]
    except KeyError:
        raise ConfigError(
            f"alt simulator profile {name!r} is unknown; choose one of {', '.join(ALT_PROFILES)}"
        ) from None
