"""Each camera's radiometric ranges against the room's multi-camera geometry, while it runs.

A camera's range comes from its spot's brightness alone; a position solved with two or more
cameras is fixed by the others' bearings as well. Their ratio — the camera's range over the
range the solved position predicts for it (``d / sqrt(P(θe))``, see
:mod:`space.fusion.range_model`) — stays at 1 while the camera's radiometric calibration
holds, and moves when the emitter drifts, the lens gets dirty or the exposure changes (a range
scales as 1/sqrt(irradiance): 4 % less light reads 2 % long).

:class:`RangeCheck` keeps per camera the last ``window`` samples of ln(ratio) and reports
their median (robust to the odd mis-association) as a ratio, with the number of samples seen.
No I/O.
"""

from __future__ import annotations

import math
from collections import deque

WINDOW = 200  # samples per camera the median is taken over


class RangeCheck:
    """Per camera, a running median of ln(radiometric range / geometric range)."""

    def __init__(self, window: int = WINDOW) -> None:
        if window < 1:
            raise ValueError(f"range check: window {window} must be at least 1")
        self.window = window
        self._logs: dict[str, deque[float]] = {}
        self._counts: dict[str, int] = {}

    def add(self, camera: str, range_m: float, geometric_m: float) -> None:
        """One sample: the camera's range (m) of an IRED whose position other cameras' bearings
        fixed, and the range that position predicts for the camera (m). Non-finite or
        non-positive values are ignored."""
        if not (math.isfinite(range_m) and math.isfinite(geometric_m)):
            return
        if range_m <= 0 or geometric_m <= 0:
            return
        logs = self._logs.get(camera)
        if logs is None:
            logs = self._logs[camera] = deque(maxlen=self.window)
        logs.append(math.log(range_m / geometric_m))
        self._counts[camera] = self._counts.get(camera, 0) + 1

    def ratios(self) -> dict[str, float]:
        """Camera -> median ratio over its window (1.0: consistent; 1.03: ranges 3 % long)."""
        out = {}
        for camera, logs in self._logs.items():
            ordered = sorted(logs)
            n = len(ordered)
            mid = ordered[n // 2] if n % 2 else 0.5 * (ordered[n // 2 - 1] + ordered[n // 2])
            out[camera] = math.exp(mid)
        return out

    def samples(self) -> dict[str, int]:
        """Camera -> samples taken since start."""
        return dict(self._counts)
