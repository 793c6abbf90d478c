"""Fitting the monotone inverse-response model to a sampled exposure stack.

The scene obeys ``y(M_pj) = E_p (t_j + d) + b``: ``y`` the model of :mod:`_response_spline`,
``M_pj`` the grey level of pixel location p at exposure ``t_j``, ``E_p`` that location's
irradiance, ``b`` the black-level pedestal in the units of ``y``, and ``d`` the camera's
exposure offset (real sensors integrate a little longer or shorter than commanded; at short
exposures the difference bends a response fitted without it). ``b`` and ``d`` are told apart
because ``E_p d`` grows with irradiance and ``b`` does not.

Noise lives in the observed grey level, so residuals are measured in grey levels,
``r = (y(M) - b - E (t + d)) / y'(M)``; measured in irradiance they would reward a curve that
is flat where samples are dense. The fit minimises ``sum r^2`` plus a curvature penalty on
``y`` (zero for a straight line) over the weights ``w >= 0``, ``b`` and ``d``, with the rise of
``y`` across the exposure window fixed to 1 (the scale is arbitrary). For given parameters the
best ``E_p`` has a closed form, so Gauss–Newton steps run on the parameters alone with each
location's irradiance projected out (variable projection); a linear least-squares fit in
irradiance units with ``d = 0`` starts it.

Which samples count matters as much: a sample kept or dropped by its own noisy level has that
noise censored near the window's ends, which bends the curve there. So after the start, each
sample is kept by the level the current fit predicts for it from its location's other samples,
and, of the observed levels, only those clear of the darkest and the clipped level by three
noise standard deviations.

The inverse with the pedestal removed is ``g(M) = (y(M) - b) / (y(top) - b)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import lsq_linear

from space.calibration._response_spline import MonotoneBasis, level_of
from space.calibration._response_stack import Samples
from space.errors import CalibrationError

DEFAULT_FUNCTIONS = 12
DEFAULT_SMOOTHING = 1e-4
ROUNDS = 2
ITERATIONS = 20
CLEARANCE_SIGMAS = 3.0


@dataclass(frozen=True, eq=False)
class SplineFit:
    """``table``: (2**bits,) inverse with the pedestal removed, top level 1.0; ``pedestal``:
    removed in the table's units; ``black_level``: grey level where the table crosses 0;
    ``exposure_offset_s``: actual minus commanded exposure; ``residual_levels``: RMS
    residual in grey levels; ``samples``: (pixel, exposure) samples fitted; ``pixels``: pixel
    locations they come from."""

    table: np.ndarray
    pedestal: float
    black_level: float
    exposure_offset_s: float
    residual_levels: float
    samples: int
    pixels: int


def _solve(
    matrix: np.ndarray, linear: np.ndarray, scale_row: np.ndarray, lower: np.ndarray
) -> np.ndarray:
    """Minimise ``x'Ax - 2 linear'x`` with ``scale_row . x = 1`` and ``x >= lower``."""
    size = matrix.shape[0]
    matrix = matrix + 1e-12 * np.trace(matrix) / size * np.eye(size)
    factor = np.linalg.cholesky(matrix)
    heavy = np.sqrt(1e6 * np.trace(matrix)) / max(float(np.linalg.norm(scale_row)), 1e-300)
    system = np.vstack((factor.T, heavy * scale_row))
    target = np.concatenate((np.linalg.solve(factor, linear), [heavy]))
    return lsq_linear(system, target, bounds=(lower, np.inf), method="bvls").x


def _projected(rows: np.ndarray, along: np.ndarray) -> np.ndarray:
    """``rows`` (P, J, n) with each location's component along ``along`` (P, J) removed."""
    norm = np.sqrt((along * along).sum(axis=1, keepdims=True))
    unit = along / np.where(norm > 0, norm, 1.0)
    return rows - unit[:, :, None] * np.einsum("pj,pjn->pn", unit, rows)[:, None, :]


def _spread(values: np.ndarray) -> float:
    """Robust standard deviation (scaled median absolute deviation) of (N,) values."""
    if values.size < 5:
        return 0.0
    return float(1.4826 * np.median(np.abs(values - np.median(values))))


class _Problem:
    """The sampled stack and the basis tabulated per grey level, for one fit.

    Parameters ``theta``: ``functions`` weights, then the pedestal ``b``, then the exposure
    offset ``d`` in seconds.
    """

    def __init__(self, samples: Samples, functions: int, smoothing: float) -> None:
        window = samples.window
        self.samples, self.window, self.k = samples, window, functions
        self.top = float(window.clip_level)
        self.basis = MonotoneBasis(functions, self.top)
        grid = np.arange(window.clip_level + 1, dtype=np.float64)
        self.values = self.basis.values(grid)
        self.slopes = self.basis.values(grid, order=1)
        bend = self.basis.values(grid, order=2)
        roughness = np.zeros((functions + 2, functions + 2))
        roughness[:functions, :functions] = bend.T @ bend
        self.roughness = roughness / np.trace(roughness)
        self.smoothing = smoothing
        ends = self.basis.values(np.array([window.low_level, min(window.high_level, self.top)]))
        self.scale_row = np.concatenate((ends[1] - ends[0], [0.0, 0.0]))
        self.levels, self.t = samples.levels, samples.exposures_s
        # Weights are non-negative; the offset may not cancel half the shortest exposure.
        self.lower = np.concatenate((np.zeros(functions), [-np.inf, -0.5 * float(self.t[0])]))
        self.unclipped = window.unclipped(samples.levels)

    def curve(self, theta: np.ndarray) -> np.ndarray:
        return np.maximum.accumulate(self.values @ theta[: self.k])

    def start(self) -> np.ndarray:
        """Linear fit in irradiance units over the observed exposure window, no offset."""
        weight = self.samples.usable.astype(np.float64)
        design = np.concatenate(
            (self.values[self.levels], -np.ones((*self.levels.shape, 1))), axis=2
        )
        rows = _projected(design * weight[:, :, None], weight * self.t)
        normal = np.einsum("pjn,pjm->nm", rows, rows)
        penalty = self.smoothing * np.trace(normal) * self.roughness[:-1, :-1]
        theta = _solve(
            normal + penalty, np.zeros(normal.shape[0]), self.scale_row[:-1], self.lower[:-1]
        )
        return np.concatenate((theta, [0.0]))

    def _state(self, theta: np.ndarray, weight: np.ndarray):
        """Per-sample model ``y - b``, slope ``y'``, actual exposure ``t + d``, irradiance
        ``E`` and residual in grey levels, unweighted (0 where ``weight`` is 0)."""
        w, pedestal, offset = theta[: self.k], theta[self.k], theta[self.k + 1]
        slope = self.slopes @ w
        slope = np.maximum(slope, 1e-9 * max(float(slope.max()), 1e-300))[self.levels]
        model = self.values[self.levels] @ w - pedestal
        exposure = self.t + offset
        a = (weight / slope) ** 2
        irradiance = (a * exposure * model).sum(axis=1, keepdims=True) / np.maximum(
            (a * exposure * exposure).sum(axis=1, keepdims=True), 1e-300
        )
        residual = np.where(weight > 0, (model - irradiance * exposure) / slope, 0.0)
        return model, slope, exposure, irradiance, residual

    def objective(self, theta: np.ndarray, weight: np.ndarray, penalty: np.ndarray) -> float:
        residual = weight * self._state(theta, weight)[4]
        return float((residual * residual).sum() + theta @ penalty @ theta)

    def refine(self, theta: np.ndarray, weight: np.ndarray) -> np.ndarray:
        """Levenberg–Marquardt on the weighted grey-level residuals, irradiances projected out.

        ``weight``: (P, J) weight per sample (inverse noise in grey levels), 0 to leave out.
        """
        penalty = None
        damping = 1e-3
        basis_at, slopes_at = self.values[self.levels], self.slopes[self.levels]
        for _ in range(ITERATIONS):
            _, slope, exposure, irradiance, residual = self._state(theta, weight)
            jac = np.concatenate(
                (
                    basis_at - residual[:, :, None] * slopes_at,
                    -np.ones((*slope.shape, 1)),
                    -np.broadcast_to(irradiance, slope.shape)[:, :, None],
                ),
                axis=2,
            )
            jac = _projected(jac * (weight / slope)[:, :, None], weight * exposure / slope)
            residual = weight * residual
            normal = np.einsum("pjn,pjm->nm", jac, jac)
            gradient = np.einsum("pjn,pj->n", jac, residual)
            if penalty is None:
                penalty = self.smoothing * np.trace(normal[: self.k, : self.k]) * self.roughness
            current = float((residual * residual).sum() + theta @ penalty @ theta)
            while damping < 1e12:
                scaled = normal + damping * np.diag(np.diag(normal))
                trial = _solve(
                    scaled + penalty, scaled @ theta - gradient, self.scale_row, self.lower
                )
                value = self.objective(trial, weight, penalty)
                if value <= current:
                    break
                damping *= 4.0
            else:
                break
            change = np.abs(trial - theta)[: self.k + 1].max() / np.abs(theta[: self.k + 1]).max()
            theta, damping = trial, max(damping / 3.0, 1e-9)
            if current - value <= 1e-7 * current or change < 1e-7:
                break
        return theta

    def choose(self, theta: np.ndarray, weight: np.ndarray) -> np.ndarray:
        """(P, J) weights (1 or 0) of the samples to fit next, kept by the level predicted from
        the location's other samples under ``theta`` (which was fitted with ``weight``)."""
        model, slope, exposure, _, residual = self._state(theta, weight)
        a = (weight / slope) ** 2 * exposure
        s_ty = (a * model).sum(axis=1, keepdims=True) - a * model
        s_tt = (a * exposure).sum(axis=1, keepdims=True) - a * exposure
        enough = s_tt > 1e-12 * max(float(s_tt.max()), 1e-300)
        irradiance = np.where(enough, s_ty / np.where(enough, s_tt, 1.0), 0.0)
        predicted = level_of(self.curve(theta), irradiance * exposure + theta[self.k])
        window, used = self.window, weight > 0
        edge = 0.1 * (window.high_level - window.low_level)
        low_edge = used & (self.levels < window.low_level + edge)
        high_edge = used & (self.levels > window.high_level - edge)
        low = max(
            window.low_level,
            window.floor_level + 0.5 + CLEARANCE_SIGMAS * _spread(residual[low_edge]),
        )
        high = window.high_level
        if window.clipped:
            high = min(
                high, window.clip_level - 0.5 - CLEARANCE_SIGMAS * _spread(residual[high_edge])
            )
        keep = self.unclipped & enough & (predicted > low) & (predicted < high)
        keep &= (keep.sum(axis=1) >= 2)[:, None]
        return keep.astype(np.float64)

    def result(self, theta: np.ndarray, weight: np.ndarray) -> SplineFit:
        weights, pedestal = theta[: self.k], float(theta[self.k])
        y = self.curve(theta)
        size = 2**self.samples.bits
        if self.window.clipped:
            extension = np.full(size - y.size, y[-1])
        else:
            slope = float(self.slopes[-1] @ weights)
            extension = y[-1] + slope * np.arange(1, size - y.size + 1)
        y = np.concatenate((y, extension))
        rise = y[-1] - pedestal
        if not rise > 0:
            raise CalibrationError("response stack: the fitted response does not rise")
        used = weight > 0
        residual = self._state(theta, weight)[4][used]
        return SplineFit(
            table=(y - pedestal) / rise,
            pedestal=float(pedestal / rise),
            black_level=float(level_of(y, pedestal)),
            exposure_offset_s=float(theta[self.k + 1]),
            residual_levels=float(np.sqrt(np.mean(residual * residual))),
            samples=int(used.sum()),
            pixels=int(used.any(axis=1).sum()),
        )


def fit_monotone_spline(
    samples: Samples,
    functions: int = DEFAULT_FUNCTIONS,
    smoothing: float = DEFAULT_SMOOTHING,
    rounds: int = ROUNDS,
) -> SplineFit:
    """Fit the monotone model to sampled stack data; see the module docstring."""
    problem = _Problem(samples, functions, smoothing)
    theta = problem.start()
    weight = samples.usable.astype(np.float64)
    for _ in range(rounds):
        picked = problem.choose(theta, weight)
        if not picked.any():
            break
        weight = picked
        theta = problem.refine(theta, weight)
    return problem.result(theta, weight)
