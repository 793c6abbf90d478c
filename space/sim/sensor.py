"""The main renderer's sensor: collected charge -> ADC codes, and the fixed patterns.

Expected electrons per pixel become Poisson counts (shot noise), clip at the full well, get
Gaussian read noise, and are converted by the ADC (gain, black-level pedestal, rounding,
clipping to its range). Pixel gains vary by a fixed pattern (PRNU) that belongs to the unit,
and residual ambient light varies smoothly across the image.
"""

from __future__ import annotations

import zlib

import numpy as np

from space.sim.profiles import SensorModel


def electrons_to_dn(
    mean_e: np.ndarray, sensor: SensorModel, rng: np.random.Generator
) -> np.ndarray:
    """(H, W) expected electrons -> (H, W) uint16 ADC codes, with the profile's noise."""
    if sensor.shot_noise:
        charge = rng.poisson(mean_e).astype(np.float32)
    else:
        charge = np.asarray(mean_e, dtype=np.float32)
    np.minimum(charge, np.float32(sensor.full_well_e), out=charge)
    if sensor.read_noise_e > 0:
        charge += rng.standard_normal(charge.shape, dtype=np.float32) * np.float32(
            sensor.read_noise_e
        )
    dn = charge * np.float32(sensor.adc_gain_dn_per_e) + np.float32(sensor.black_level_dn)
    np.rint(dn, out=dn)
    np.clip(dn, 0, sensor.adc_max, out=dn)
    return dn.astype(np.uint16)


def prnu_map(sensor: SensorModel, unit: str) -> np.ndarray | None:
    """(H, W) float32 pixel gains (mean 1) of the unit named ``unit``; None without PRNU."""
    if sensor.prnu <= 0:
        return None
    rng = np.random.default_rng([zlib.crc32(unit.encode()), 0x9A1])
    gains = rng.standard_normal((sensor.height_px, sensor.width_px), dtype=np.float32)
    return 1.0 + np.float32(sensor.prnu) * gains


def ambient_rows(sensor: SensorModel, rows: np.ndarray) -> np.ndarray:
    """(n, 1) ambient photo-electron rate (e-/s) for image ``rows`` (may lie off the sensor)."""
    position = rows.astype(np.float64) / max(sensor.height_px - 1, 1) - 0.5
    rate = sensor.ambient_e_per_s * (1.0 + sensor.ambient_gradient * position)
    return np.clip(rate, 0.0, None)[:, None].astype(np.float32)
