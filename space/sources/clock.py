"""Clocks for camera nodes and simulated sources: wall time, or simulated time.

A node paces its brackets and stamps its status with a clock; a simulated source stamps its
frames with the same clock and waits on it for each frame's duration. With :class:`WallClock`
that is real time (a simulated camera then runs paced to wall time, dropping rate when the
renderer cannot keep up); with :class:`SimulatedClock` waiting only moves simulated time on,
so a simulated room runs as fast as the machine renders it, with timestamps as if in real time.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol


class Clock(Protocol):
    """Time on the room's clock, ns."""

    def now_ns(self) -> int: ...

    def sleep_until(self, timestamp_ns: int, stop: threading.Event | None = None) -> bool:
        """Wait until ``timestamp_ns``; False if ``stop`` was set first."""
        ...


class WallClock:
    """Real time: ns since the Unix epoch; sleeping wakes early when the sleep's ``stop`` or
    the clock's own ``stop`` (a node's stop event, for sleeps that are not given one) is set."""

    def __init__(self, stop: threading.Event | None = None) -> None:
        self.stop = stop

    def now_ns(self) -> int:
        return time.time_ns()

    def sleep_until(self, timestamp_ns: int, stop: threading.Event | None = None) -> bool:
        events = [e for e in (stop, self.stop) if e is not None]
        while True:
            remaining_s = (timestamp_ns - time.time_ns()) * 1e-9
            if any(e.is_set() for e in events):
                return False
            if remaining_s <= 0:
                return True
            if not events:
                time.sleep(remaining_s)
            elif events[0].wait(remaining_s if len(events) == 1 else min(remaining_s, 0.02)):
                return False


class SimulatedClock:
    """Simulated time starting at ``start_ns`` (default: now): ``sleep_until`` jumps forward
    at once and never goes back."""

    def __init__(self, start_ns: int | None = None) -> None:
        self._now_ns = time.time_ns() if start_ns is None else int(start_ns)
        self._lock = threading.Lock()

    def now_ns(self) -> int:
        return self._now_ns

    def sleep_until(self, timestamp_ns: int, stop: threading.Event | None = None) -> bool:
        if stop is not None and stop.is_set():
            return False
        with self._lock:
            self._now_ns = max(self._now_ns, int(timestamp_ns))
        return True
