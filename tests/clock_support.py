"""A test clock for stop requests: one that moves on only after a long wall-time wait."""

from __future__ import annotations

import threading
import time


class HeldClock:
    """A room clock that moves on only after ``hold_s`` of wall time (like a shared clock
    whose conductor is slow or gone); a sleep given a ``stop`` ends as soon as it is set."""

    def __init__(self, start_ns: int, hold_s: float) -> None:
        self._now_ns = start_ns
        self.hold_s = hold_s

    def now_ns(self) -> int:
        return self._now_ns

    def sleep_until(self, timestamp_ns: int, stop: threading.Event | None = None) -> bool:
        if timestamp_ns > self._now_ns:
            if stop is None:
                time.sleep(self.hold_s)
            elif stop.wait(self.hold_s):
                return False
            self._now_ns = timestamp_ns
        return stop is None or not stop.is_set()
