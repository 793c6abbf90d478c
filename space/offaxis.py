"""Off-axis radiometry (pure): the camera's falloff V(θc) and the emitter's pattern P(θe).

The paper keeps camera and IRED on one axis. In a room the light reaching a spot's ROI is
scaled by the camera's off-axis falloff ``V(θc)`` (θc: angle of the ray from the optical
axis; natural vignetting and the lens's own, calibrated per camera) and by the emitter's
radiation pattern ``P(θe)`` (θe: angle between the IRED's axis and the direction to the
camera). Both are 1 on axis; the distance of eq. 5 uses ``gain = V(θc) · P(θe)``.

A falloff is an even polynomial in θ, or a table of V at angles joined by a monotone cubic
(PCHIP): a lens's mechanical vignetting bends V sharply where a stop starts to clip the
beam, which no low-order polynomial follows. In a calibration file the table comes with the
polynomial fit of the same falloff, so readers that know only polynomials still get one
(:meth:`Falloff.file_keys`, :meth:`Falloff.from_file_keys`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.interpolate import PchipInterpolator

from space.errors import CalibrationError

POLYNOMIAL_MODEL = "1 + sum a_i theta^(2i)"
TABLE_MODEL = "monotone cubic (PCHIP, even in theta) through table_theta_rad, table_value"
FILE_KEYS = ("coefficients", "max_theta_rad", "table_theta_rad", "table_value")


@dataclass(frozen=True, eq=False)
class Falloff:
    """Relative transmission V(θ) off the optical axis, calibrated for ``θ ≤ max_theta_rad``.

    ``coefficients``: (n,) the a_i of ``V(θ) = 1 + Σ_i a_i θ^(2i)``, i = 1..n; an empty array
    is a camera without falloff.

    ``table_theta_rad`` (K,) and ``table_value`` (K,), K ≥ 2: V at increasing angles from 0
    (where V is 1), joined by a PCHIP curve mirrored about θ = 0 (so V is even and flat on
    axis, and monotone wherever the table is). Beyond the last angle V goes on straight with
    the curve's last slope, between 0 and the last value. When a table is given it is the
    falloff and ``coefficients`` only its polynomial approximation for older readers.
    """

    coefficients: np.ndarray
    max_theta_rad: float = math.pi / 2
    table_theta_rad: np.ndarray | None = None
    table_value: np.ndarray | None = None

    def __post_init__(self) -> None:
        c = np.asarray(self.coefficients, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(c)):
            raise CalibrationError("falloff: coefficients are not finite")
        object.__setattr__(self, "coefficients", c)
        if (self.table_theta_rad is None) != (self.table_value is None):
            raise CalibrationError("falloff: a table needs both its angles and its values")
        if self.table_theta_rad is not None:
            theta, value = _check_table(self.table_theta_rad, self.table_value)
            object.__setattr__(self, "table_theta_rad", theta)
            object.__setattr__(self, "table_value", value)
            mirrored = PchipInterpolator(
                np.r_[-theta[:0:-1], theta], np.r_[value[:0:-1], value], extrapolate=False
            )
            end_slope = float(mirrored.derivative()(theta[-1]))
            object.__setattr__(self, "_curve", (mirrored, end_slope))

    @property
    def has_table(self) -> bool:
        return self.table_theta_rad is not None

    @property
    def model(self) -> str:
        """What the file's numbers mean, in words."""
        return TABLE_MODEL if self.has_table else POLYNOMIAL_MODEL

    def __call__(self, theta_rad: np.ndarray | float) -> np.ndarray:
        """Relative transmission at ``theta_rad`` (any shape)."""
        if self.has_table:
            return self._table(np.asarray(theta_rad, dtype=np.float64))
        return self.polynomial(theta_rad)

    def polynomial(self, theta_rad: np.ndarray | float) -> np.ndarray:
        """The polynomial ``1 + Σ a_i θ^(2i)`` at ``theta_rad`` (any shape)."""
        t2 = np.square(np.asarray(theta_rad, dtype=np.float64))
        v = np.ones_like(t2)
        power = np.ones_like(t2)
        for a in self.coefficients:
            power = power * t2
            v = v + a * power
        return v

    def _table(self, theta: np.ndarray) -> np.ndarray:
        curve, end_slope = self._curve
        t = np.abs(theta)
        last_theta, last_value = float(self.table_theta_rad[-1]), float(self.table_value[-1])
        beyond = np.clip(last_value + end_slope * (t - last_theta), 0.0, last_value)
        inside = np.maximum(curve(np.minimum(t, last_theta)), 0.0)  # rounding below 0
        return np.where(t > last_theta, beyond, inside)

    def file_keys(self) -> dict[str, Any]:
        """The numbers of a ``[falloff]`` section (TOML-ready lists and floats)."""
        keys: dict[str, Any] = {
            "coefficients": [float(x) for x in self.coefficients],
            "max_theta_rad": float(self.max_theta_rad),
        }
        if self.has_table:
            keys["table_theta_rad"] = [float(x) for x in self.table_theta_rad]
            keys["table_value"] = [float(x) for x in self.table_value]
        return keys

    @classmethod
    def from_file_keys(cls, section: Mapping[str, Any]) -> Falloff:
        """A falloff from a ``[falloff]`` section (polynomial only, or with a table)."""
        if "coefficients" not in section:
            raise CalibrationError("missing key 'coefficients'")
        theta, value = section.get("table_theta_rad"), section.get("table_value")
        return cls(
            np.asarray(section["coefficients"], dtype=np.float64),
            float(section.get("max_theta_rad", math.pi / 2)),
            None if theta is None else np.asarray(theta, dtype=np.float64),
            None if value is None else np.asarray(value, dtype=np.float64),
        )


def _check_table(theta_rad: object, value: object) -> tuple[np.ndarray, np.ndarray]:
    theta = np.array(theta_rad, dtype=np.float64).reshape(-1)
    v = np.array(value, dtype=np.float64).reshape(-1)
    if theta.size != v.size or theta.size < 2:
        raise CalibrationError(
            f"falloff table: {theta.size} angles and {v.size} values; at least 2 of each, "
            "as many angles as values"
        )
    if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(v))):
        raise CalibrationError("falloff table: angles and values must be finite")
    if theta[0] != 0.0 or not np.all(np.diff(theta) > 0):
        raise CalibrationError("falloff table: angles must start at 0 and increase")
    if abs(v[0] - 1.0) > 1e-9 or np.any(v < 0):
        raise CalibrationError("falloff table: values must be 1 on axis and never negative")
    theta.setflags(write=False)
    v.setflags(write=False)
    return theta, v


NO_FALLOFF = Falloff(np.zeros(0))


@dataclass(frozen=True)
class EmitterPattern:
    """``P(θ) = cos(θ)^m`` for θ < 90°, 0 behind the emitter."""

    m: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.m) and self.m >= 0):
            raise CalibrationError(f"emitter pattern: exponent m must be ≥ 0, got {self.m}")

    @classmethod
    def from_half_angle(cls, half_angle_deg: float) -> EmitterPattern:
        """The cos^m lobe whose intensity halves at ``half_angle_deg`` (datasheet ±φ)."""
        if not 0 < half_angle_deg < 90:
            raise CalibrationError(
                f"emitter pattern: half-angle must be in (0, 90) degrees, got {half_angle_deg}"
            )
        return cls(math.log(0.5) / math.log(math.cos(math.radians(half_angle_deg))))

    def __call__(self, theta_rad: np.ndarray | float) -> np.ndarray:
        c = np.cos(np.asarray(theta_rad, dtype=np.float64))
        return np.where(c > 0, np.abs(c) ** self.m, 0.0)
