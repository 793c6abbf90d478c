"""Named parameter sets of the main simulator: emitter, filter, lens, sensor and output curve.

A profile describes one physical camera model and one IRED model; ``get_profile`` returns
them by name. The ``camera_id`` given to a camera names the unit (its fixed-pattern noise),
the seed only the noise and drift realisation, so captures of one unit made with different
seeds share every property the estimator calibrates.

- ``paper``: the paper's bench (Basler-class 1280×1024 CCD, 950 nm / 40 nm interference
  filter in front of a 16 mm f/1.4 lens focused far away, SFH 42xx-class IRED), every
  non-ideality on.
- ``noise_free``: the same chain without shot/read noise, fixed-pattern noise, thermal drift
  and emitter non-linearity, quantised to 16 bits.
- ``room``: a wide-angle (≈ 84° horizontal) NIR CMOS room camera with an 850 nm long-pass
  filter, for cameras high in a room's corners and IREDs on robots.
SI units throughout; every name carries its unit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from space.errors import ConfigError


@dataclass(frozen=True)
class EmitterModel:
    """An IRED: intensity from drive current, radiation pattern, spectrum, thermal drift.

    On-axis radiant intensity ``I = efficiency · softplus(i − threshold) / (1 + i/droop) ·
    (1 + temp_coeff · (T_j − T_ref))`` with the junction at ``T_j = T_ambient + wander(t) +
    R_th · V_f · i``. Pattern ``cos^m θe`` with ``m`` from the datasheet half-angle.
    """

    efficiency_w_sr_per_a: float
    threshold_a: float = 0.6e-3
    threshold_softness_a: float = 0.15e-3
    droop_a: float = 1.0
    half_angle_rad: float = math.radians(60.0)
    wavelength_m: float = 950e-9
    spectral_fwhm_m: float = 45e-9
    wavelength_shift_m_per_k: float = 0.3e-9
    thermal_resistance_k_per_w: float = 450.0
    forward_voltage_v: float = 1.3
    intensity_temp_coeff_per_k: float = -0.005
    ambient_temp_c: float = 24.0
    reference_temp_c: float = 25.0
    wander_amplitude_k: float = 0.25
    wander_period_s: float = 1200.0
    source_size_m: float = 0.4e-3


@dataclass(frozen=True)
class FilterModel:
    """The optical filter in front of the lens.

    ``bandpass``: super-Gaussian of full width ``width_m`` centred on ``edge_m``;
    ``longpass``: logistic edge at ``edge_m`` of width ``width_m``. Both shift to shorter
    wavelengths off axis as ``λ(θ) = λ(0)·sqrt(1 − (sin θ / effective_index)²)``.
    """

    kind: str
    edge_m: float
    width_m: float
    peak_transmission: float
    order: float = 3.0
    effective_index: float = 2.0


@dataclass(frozen=True)
class LensModel:
    """A thin lens with distortion, aberrations, flare and vignetting.

    ``distortion``: OpenCV (k1, k2, p1, p2, k3). ``principal_offset_px``: principal point minus
    the image centre. ``aberration_sigma_px``: Gaussian blur on axis, growing by
    ``field_sigma_px`` (in quadrature) towards the image corner. ``halo_fraction`` of the
    light goes into a wide Gaussian flare of ``halo_sigma_px``. Off axis the entrance pupil
    grows by ``1 + pupil_growth·sin²θ`` (wide-angle designs) and a stop of
    ``stop_radius_m`` at ``stop_distance_m`` in front of the pupil clips the beam
    (mechanical vignetting).
    """

    focal_length_m: float
    f_number: float
    focus_distance_m: float
    transmission: float
    distortion: tuple[float, float, float, float, float]
    principal_offset_px: tuple[float, float]
    aspect: float
    aberration_sigma_px: float
    field_sigma_px: float
    halo_fraction: float
    halo_sigma_px: float
    pupil_growth: float
    stop_radius_m: float
    stop_distance_m: float

    @property
    def aperture_diameter_m(self) -> float:
        return self.focal_length_m / self.f_number


@dataclass(frozen=True)
class SensorModel:
    """Pixel array, noise and ADC.

    ``qe``: quantum efficiency at 950 nm, varying by ``qe_slope_per_m`` (relative, per metre
    of wavelength). ``ambient_e_per_s``: residual ambient photo-electrons per pixel per second
    on axis, varying by ``ambient_gradient`` top to bottom. ``prnu``: relative pixel gain
    spread. The ADC applies ``adc_gain_dn_per_e`` and adds ``black_level_dn``. The applied
    exposure is the command rounded to ``exposure_step_s``; charge integrates for
    ``exposure_offset_s`` longer than that. ``readout_s``: time between consecutive frames
    beyond the exposure.
    """

    width_px: int
    height_px: int
    pixel_pitch_m: float
    qe: float
    qe_slope_per_m: float
    full_well_e: float
    read_noise_e: float
    dark_current_e_per_s: float
    ambient_e_per_s: float
    ambient_gradient: float
    prnu: float
    adc_bits: int
    adc_gain_dn_per_e: float
    black_level_dn: float
    exposure_step_s: float
    exposure_offset_s: float
    readout_s: float
    shot_noise: bool = True

    @property
    def adc_max(self) -> int:
        return 2**self.adc_bits - 1


@dataclass(frozen=True)
class ResponseModel:
    """The camera's output curve from normalised ADC code ``x`` to output level.

    A soft shoulder above ``knee`` (``x → knee + w(1 − e^{−(x−knee)/w})``, renormalised),
    then a power law of ``exponent`` with a linear toe below ``toe_end`` (value and slope
    continuous), quantised to ``output_bits``.
    """

    output_bits: int
    exponent: float
    toe_end: float
    knee: float
    shoulder_width: float


@dataclass(frozen=True)
class SimProfile:
    """Everything the main renderer needs to know about one camera model and one IRED."""

    name: str
    emitter: EmitterModel
    filter: FilterModel
    lens: LensModel
    sensor: SensorModel
    response: ResponseModel


_PAPER_SENSOR = SensorModel(
    width_px=1280,
    height_px=1024,
    pixel_pitch_m=5.3e-6,
    qe=0.06,
    qe_slope_per_m=-0.015e9,
    full_well_e=10_500.0,
    read_noise_e=5.0,
    dark_current_e_per_s=30.0,
    ambient_e_per_s=250.0,
    ambient_gradient=0.1,
    prnu=0.006,
    adc_bits=12,
    adc_gain_dn_per_e=(4095 + 12 - 16) / 10_500.0,
    black_level_dn=16.0,
    exposure_step_s=1e-6,
    exposure_offset_s=14e-6,
    readout_s=16.7e-3,
)

_PAPER = SimProfile(
    name="paper",
    emitter=EmitterModel(efficiency_w_sr_per_a=0.0125),
    filter=FilterModel(kind="bandpass", edge_m=950e-9, width_m=40e-9, peak_transmission=0.5),
    lens=LensModel(
        focal_length_m=16e-3,
        f_number=1.4,
        focus_distance_m=100.0,
        transmission=0.85,
        distortion=(-0.08, 0.12, 1e-4, -2e-4, 0.0),
        principal_offset_px=(3.7, -2.1),
        aspect=1.0,
        aberration_sigma_px=1.0,
        field_sigma_px=0.5,
        halo_fraction=0.02,
        halo_sigma_px=15.0,
        pupil_growth=0.0,
        stop_radius_m=8.5e-3,
        stop_distance_m=20e-3,
    ),
    sensor=_PAPER_SENSOR,
    response=ResponseModel(
        output_bits=8, exponent=0.5, toe_end=0.012, knee=0.75, shoulder_width=0.35
    ),
)

_NOISE_FREE = replace(
    _PAPER,
    name="noise_free",
    emitter=replace(
        _PAPER.emitter,
        threshold_softness_a=0.0,
        droop_a=math.inf,
        thermal_resistance_k_per_w=0.0,
        wander_amplitude_k=0.0,
    ),
    sensor=replace(
        _PAPER_SENSOR,
        read_noise_e=0.0,
        prnu=0.0,
        ambient_gradient=0.0,
        adc_bits=16,
        adc_gain_dn_per_e=(65535 + 192 - 256) / 10_500.0,
        black_level_dn=256.0,
        shot_noise=False,
    ),
    response=replace(_PAPER.response, output_bits=16),
)

_ROOM = SimProfile(
    name="room",
    emitter=EmitterModel(efficiency_w_sr_per_a=0.030),
    filter=FilterModel(
        kind="longpass", edge_m=850e-9, width_m=8e-9, peak_transmission=0.92, order=1.0
    ),
    lens=LensModel(
        focal_length_m=4.2e-3,
        f_number=4.0,
        focus_distance_m=1.2,
        transmission=0.88,
        distortion=(-0.30, 0.09, 4e-4, -3e-4, -0.01),
        principal_offset_px=(-5.2, 4.4),
        aspect=1.0005,
        aberration_sigma_px=1.0,
        field_sigma_px=0.8,
        halo_fraction=0.03,
        halo_sigma_px=12.0,
        pupil_growth=0.25,
        stop_radius_m=3.0e-3,
        stop_distance_m=2.5e-3,
    ),
    sensor=SensorModel(
        width_px=1280,
        height_px=1024,
        pixel_pitch_m=4.8e-6,
        qe=0.22,
        qe_slope_per_m=-0.010e9,
        full_well_e=9_000.0,
        read_noise_e=6.0,
        dark_current_e_per_s=60.0,
        ambient_e_per_s=1500.0,
        ambient_gradient=0.3,
        prnu=0.008,
        adc_bits=12,
        adc_gain_dn_per_e=(4095 + 10 - 24) / 9_000.0,
        black_level_dn=24.0,
        exposure_step_s=1e-6,
        exposure_offset_s=22e-6,
        readout_s=10e-3,
    ),
    response=ResponseModel(
        output_bits=8, exponent=0.55, toe_end=0.01, knee=0.8, shoulder_width=0.3
    ),
)

PROFILES: dict[str, SimProfile] = {p.name: p for p in (_PAPER, _NOISE_FREE, _ROOM)}


def get_profile(name: str) -> SimProfile:
    """The named profile (``paper``, ``noise_free`` or ``room``); ConfigError if unknown."""
    try:
        return PROFILES[name]
    except KeyError:
        raise ConfigError(
            f"simulator profile {name!r} is unknown; choose one of {', '.join(PROFILES)}"
        ) from None
