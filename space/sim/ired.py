"""The IRED of the main renderer: radiant intensity, radiation pattern, spectrum, drift.

An IRED's light output is near-linear in drive current above a small threshold, droops
slightly at high current and falls as the junction warms (self-heating with the current plus a
slow wander of the ambient temperature). Its peak wavelength shifts with temperature, which
changes how much of its spectrum passes a narrow filter.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import constants

from space.sim.profiles import EmitterModel, FilterModel, SensorModel

# Wavelength grid for the spectral integrals: (n,) metres, 1 nm steps.
WAVELENGTH_GRID_M = np.arange(750e-9, 1150.5e-9, 1e-9)


def junction_temp_c(model: EmitterModel, current_a: float, time_s: float, drift_seed: int) -> float:
    """Junction temperature (°C) at ``time_s`` on the capture clock for this IRED unit."""
    phase = 2 * math.pi * np.random.default_rng([drift_seed, 0x51D]).random()
    wander = model.wander_amplitude_k * math.sin(
        2 * math.pi * time_s / model.wander_period_s + phase
    )
    heating = model.thermal_resistance_k_per_w * model.forward_voltage_v * current_a
    return model.ambient_temp_c + wander + heating


def intensity_w_sr(model: EmitterModel, current_a: float, junction_c: float) -> float:
    """On-axis radiant intensity (W/sr) at ``current_a`` and junction temperature."""
    excess = current_a - model.threshold_a
    s = model.threshold_softness_a
    above = max(excess, 0.0) if s <= 0 else s * float(np.logaddexp(0.0, excess / s))
    droop = 1.0 / (1.0 + current_a / model.droop_a)
    thermal = 1.0 + model.intensity_temp_coeff_per_k * (junction_c - model.reference_temp_c)
    return model.efficiency_w_sr_per_a * above * droop * max(thermal, 0.0)


def pattern(model: EmitterModel, theta_e_rad: float) -> float:
    """Relative radiant intensity ``cos^m θe`` (1 on the IRED's axis, 0 behind it)."""
    m = math.log(0.5) / math.log(math.cos(model.half_angle_rad))
    c = math.cos(theta_e_rad)
    return c**m if c > 0 else 0.0


def filter_transmission(f: FilterModel, wavelength_m: np.ndarray, theta_rad: float) -> np.ndarray:
    """(n,) filter transmission at ``wavelength_m`` for light arriving ``theta_rad`` off axis."""
    shift = math.sqrt(1.0 - (math.sin(theta_rad) / f.effective_index) ** 2)
    edge = f.edge_m * shift
    if f.kind == "bandpass":
        x = np.abs(wavelength_m - edge) / (f.width_m / 2)
        return f.peak_transmission * np.exp(-math.log(2) * x ** (2 * f.order))
    if f.kind == "longpass":
        return f.peak_transmission / (1.0 + np.exp(-(wavelength_m - edge) / f.width_m))
    raise ValueError(f"filter kind {f.kind!r} is neither bandpass nor longpass")


def electrons_per_joule(
    model: EmitterModel, f: FilterModel, sensor: SensorModel, junction_c: float, theta_rad: float
) -> float:
    """Photo-electrons per joule of the IRED's radiant energy reaching the filter."""
    lam = WAVELENGTH_GRID_M
    peak = model.wavelength_m + model.wavelength_shift_m_per_k * (
        junction_c - model.reference_temp_c
    )
    sigma = model.spectral_fwhm_m / (2 * math.sqrt(2 * math.log(2)))
    spectrum = np.exp(-0.5 * ((lam - peak) / sigma) ** 2)
    qe = sensor.qe * np.clip(1.0 + sensor.qe_slope_per_m * (lam - 950e-9), 0.0, None)
    photons_per_j = lam / (constants.h * constants.c)
    detected = spectrum * filter_transmission(f, lam, theta_rad) * qe * photons_per_j
    return float(detected.sum() / spectrum.sum())
