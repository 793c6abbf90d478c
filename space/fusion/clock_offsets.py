"""Each camera's clock offset, estimated from its observations against the others'.

An observation's delay is the fusion node's clock when it arrived minus its capture timestamp
(the camera host's clock): the pipeline's latency plus the camera's clock offset. The latency
is much the same for every camera of a room, so a camera whose delay differs from the others'
has a clock off by the difference. Per camera, the delay is the median of its last ``window``
observations (robust to a few late ones; a clock that jumps is seen after half the window); the
room's reference is the lower median of the cameras' delays, leaving out any camera whose delay
is negative beyond ``tolerance_ns`` (its clock is ahead of the node's: a delay below zero
cannot be latency). With two cameras that picks the one whose clock agrees with the node's.
``offset_s(camera)`` is the reference minus the camera's delay: positive for a clock ahead,
negative for one behind. Cameras not heard for ``stale_ns`` are left out of the reference.

Pure bookkeeping on integers (ns); no I/O.
"""

from __future__ import annotations

import collections
import statistics


class ClockOffsets:
    """Running per-camera clock offset estimates (see the module notes)."""

    def __init__(
        self,
        *,
        window: int = 15,
        min_samples: int = 8,
        tolerance_ns: int = 5_000_000,
        stale_ns: int = 2_000_000_000,
    ) -> None:
        self.window = window
        self.min_samples = min_samples
        self.tolerance_ns = tolerance_ns
        self.stale_ns = stale_ns
        self._delays: dict[str, collections.deque[int]] = {}
        self._median_ns: dict[str, int] = {}
        self._heard_ns: dict[str, int] = {}
        self._last_ns: dict[str, int] = {}

    def add(self, camera: str, received_ns: int, timestamp_ns: int) -> None:
        """One observation of ``camera`` captured at ``timestamp_ns``, heard at ``received_ns``."""
        if self._last_ns.get(camera) == timestamp_ns:
            return  # the same capture again: one observation counts once
        self._last_ns[camera] = timestamp_ns
        delays = self._delays.get(camera)
        if delays is None:
            delays = self._delays[camera] = collections.deque(maxlen=self.window)
        delays.append(received_ns - timestamp_ns)
        self._heard_ns[camera] = received_ns
        if len(delays) >= self.min_samples:
            self._median_ns[camera] = statistics.median_low(delays)

    def reference_ns(self, now_ns: int) -> int | None:
        """The room's delay (ns): the lower median of the live cameras' delays, those ahead of
        the node's clock left out (all of them if every camera is ahead)."""
        live = [
            d for c, d in self._median_ns.items() if now_ns - self._heard_ns[c] <= self.stale_ns
        ]
        if not live:
            return None
        behind = [d for d in live if d >= -self.tolerance_ns]
        return statistics.median_low(behind or live)

    def offset_s(self, camera: str, now_ns: int) -> float | None:
        """``camera``'s clock offset (s, + ahead), None before ``min_samples`` observations."""
        delay = self._median_ns.get(camera)
        reference = self.reference_ns(now_ns)
        if delay is None or reference is None:
            return None
        return (reference - delay) / 1e9

    def offsets_s(self, now_ns: int) -> dict[str, float]:
        """Every camera with an estimate -> its offset (s)."""
        reference = self.reference_ns(now_ns)
        if reference is None:
            return {}
        return {c: (reference - d) / 1e9 for c, d in sorted(self._median_ns.items())}
