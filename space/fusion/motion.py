"""Constant-velocity motion with white-noise acceleration, and the tracks' stacked states.

State per track: [x y z vx vy vz] (m, m/s). Over dt the state moves by F = [[I, dt·I], [0, I]]
and gains the process noise q·[[dt³/3·I, dt²/2·I], [dt²/2·I, dt·I]] of a white acceleration
with spectral density q (m²/s³); q may differ per axis (robots on a floor hardly accelerate
vertically), q = diag(q_x, q_y, q_z) then.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def _block(rows: slice, cols: slice, axis: int) -> np.ndarray:
    block = np.zeros((6, 6))
    block[rows, cols] = np.diag(np.eye(3)[axis])
    return block


_POS, _VEL = slice(0, 3), slice(3, 6)
_EYE6 = np.eye(6)
# (3 axes, 3 powers of dt, 36): the unit process noise of each axis and term.
_Q_BLOCKS = np.stack(
    [
        np.stack(
            [
                _block(_POS, _POS, a),
                _block(_POS, _VEL, a) + _block(_VEL, _POS, a),
                _block(_VEL, _VEL, a),
            ]
        ).reshape(3, 36)
        for a in range(3)
    ]
)


class ProcessNoise:
    """Process noise of spectral density ``q`` m²/s³ (a scalar, or (3,) per axis x, y, z):
    called with ``dt_s``, the (6, 6) covariance gained over that time."""

    def __init__(self, q: float | np.ndarray) -> None:
        q3 = np.broadcast_to(np.asarray(q, dtype=np.float64), (3,))
        self.q = q3.copy()
        self._blocks = np.tensordot(self.q, _Q_BLOCKS, axes=1)  # (3 powers of dt, 36)

    def __call__(self, dt_s: float) -> np.ndarray:
        return np.dot((dt_s**3 / 3, dt_s * dt_s / 2, dt_s), self._blocks).reshape(6, 6)


def process_noise(dt_s: float, q: float | np.ndarray) -> np.ndarray:
    """(6, 6) process noise over ``dt_s`` s with spectral density ``q`` m²/s³: a scalar, or
    (3,) per axis x, y, z."""
    return ProcessNoise(q)(dt_s)


def transition(dt_s: float) -> np.ndarray:
    """(6, 6) state transition over ``dt_s`` s."""
    F = _EYE6.copy()
    F[0, 3] = F[1, 4] = F[2, 5] = dt_s
    return F


@dataclass
class TrackStates:
    """All tracks as stacked arrays, one row per track: ``ids`` (T,), states ``x`` (T, 6),
    covariances ``P`` (T, 6, 6), update counts ``hits``, last update times ``last_ns`` and
    ``confirmed`` flags (T,)."""

    ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    x: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))
    P: np.ndarray = field(default_factory=lambda: np.zeros((0, 6, 6)))
    hits: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    last_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    confirmed: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))

    def keep(self, mask: np.ndarray) -> None:
        """Drop the rows where ``mask`` is False."""
        for name in ("ids", "x", "P", "hits", "last_ns", "confirmed"):
            setattr(self, name, getattr(self, name)[mask])

    def add(self, track_id: int, x: np.ndarray, P: np.ndarray, time_ns: int, confirmed: bool):
        """Append a track with one update so far."""
        self.ids = np.append(self.ids, track_id)
        self.x = np.concatenate([self.x, x[None]])
        self.P = np.concatenate([self.P, P[None]])
        self.hits = np.append(self.hits, 1)
        self.last_ns = np.append(self.last_ns, time_ns)
        self.confirmed = np.append(self.confirmed, confirmed)

    def predict(self, dt_s: float, noise: ProcessNoise) -> None:
        """Move every track ``dt_s`` s forward, gaining ``noise``."""
        if not self.ids.size or dt_s == 0:
            return
        F = transition(dt_s)
        self.x = self.x @ F.T
        P = F @ self.P @ F.T
        P += noise(dt_s)
        self.P = P
