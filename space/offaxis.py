"""Off-axis radiometry (pure): the camera's falloff V(θc) and the emitter's pattern P(θe).

The paper keeps camera and IRED on one axis. In a room the light reaching a spot's ROI is
scaled by the camera's off-axis falloff ``V(θc)`` (θc: angle of the ray from the optical
axis; natural vignetting and the lens's own, calibrated per camera) and by the emitter's
radiation pattern ``P(θe)`` (θe: angle between the IRED's axis and the direction to the
camera). Both are 1 on axis; the distance of eq. 5 uses ``gain = V(θc) · P(θe)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from space.errors import CalibrationError


@dataclass(frozen=True, eq=False)
class Falloff:
    """``V(θ) = 1 + Σ_i a_i θ^(2i)``, i = 1..n, valid for ``θ ≤ max_theta_rad``.

    ``coefficients``: (n,) the a_i; an empty array is a camera without falloff.
    """

    coefficients: np.ndarray
    max_theta_rad: float = math.pi / 2

    def __post_init__(self) -> None:
        c = np.asarray(self.coefficients, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(c)):
            raise CalibrationError("falloff: coefficients are not finite")
        object.__setattr__(self, "coefficients", c)

    def __call__(self, theta_rad: np.ndarray | float) -> np.ndarray:
        """Relative transmission at ``theta_rad`` (any shape)."""
        t2 = np.square(np.asarray(theta_rad, dtype=np.float64))
        v = np.ones_like(t2)
        power = np.ones_like(t2)
        for a in self.coefficients:
            power = power * t2
            v = v + a * power
        return v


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
