"""A monotone spline basis for inverse responses, and the inversion of a monotone table.

``y(M) = sum_k w_k I_k(M)`` with ``w_k >= 0``, where ``I_k = sum_{j >= k} B_j`` sums cubic
B-splines on uniform knots over grey levels ``[0, top]``: each ``I_k`` rises from 0 at level 0
to 1 at ``top``. A B-spline whose coefficients do not decrease does not decrease, so any
non-negative weights give a smooth (C2) non-decreasing curve, and every such curve with
``y(0) = 0`` on these knots is one of them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import BSpline

from space.errors import CalibrationError

DEGREE = 3


@dataclass(frozen=True, eq=False)
class MonotoneBasis:
    """``functions`` monotone basis curves on grey levels ``[0, top]``."""

    functions: int
    top: float

    def __post_init__(self) -> None:
        if self.functions < DEGREE:
            raise CalibrationError(
                f"response model: {self.functions} basis functions, need >= {DEGREE}"
            )
        if not self.top > 0:
            raise CalibrationError(f"response model: top level {self.top:g} is not positive")

    def _spline(self) -> BSpline:
        intervals = self.functions + 1 - DEGREE
        breaks = np.linspace(0.0, self.top, intervals + 1)
        knots = np.concatenate((np.zeros(DEGREE), breaks, np.full(DEGREE, self.top)))
        splines = knots.size - DEGREE - 1
        # Column k holds the coefficients of I_{k+1}: a step from 0 to 1 at spline k+1.
        steps = (np.arange(splines)[:, None] >= np.arange(1, splines)[None, :]).astype(float)
        return BSpline(knots, steps, DEGREE, extrapolate=False)

    def values(self, levels: np.ndarray, order: int = 0) -> np.ndarray:
        """``levels``: (N,) grey levels, clamped to ``[0, top]`` -> (N, functions) basis
        values, or their ``order``-th derivatives per grey level."""
        spline = self._spline()
        if order:
            spline = spline.derivative(order)
        return spline(np.clip(np.asarray(levels, dtype=np.float64), 0.0, self.top))


def level_of(table: np.ndarray, value: np.ndarray | float) -> np.ndarray:
    """Invert a non-decreasing (L,) table: the fractional grey level(s) where ``table`` takes
    ``value``, linear between levels (on a flat run, its last level), clamped to the ends."""
    levels = np.arange(table.size, dtype=np.float64)
    running = np.maximum.accumulate(np.asarray(table, dtype=np.float64))
    rising = np.concatenate((running[1:] > running[:-1], [True]))
    return np.interp(value, running[rising], levels[rising])
