"""Giving the C heap's free memory back after a flood.

What a node receives is decoded and freed, but glibc's malloc keeps freed memory in its heap for
reuse, and a flood of megabyte payloads leaves tens of MB resident that the node will never
use again. Measured on the garbage flood of ``space bench faults`` (malformed messages of up to
4 MB on every key), in one process: Python's own objects (``tracemalloc``) grew 4.5 MB, the
main heap 36 MB, of which ``malloc_trim`` gave back 21 MB. ``malloc_trim`` walks the whole
heap holding the allocator's lock (8-30 ms measured at some 200 MB resident), so
:class:`Trimmer` calls it only once resident memory has grown ``threshold_mb`` since the last
time: a room running normally never pays for it. Nothing happens where the C library is not
glibc.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os


@functools.cache
def _malloc_trim():
    name = ctypes.util.find_library("c")
    try:
        return None if name is None else ctypes.CDLL(name).malloc_trim
    except (OSError, AttributeError):
        return None


def trim() -> bool:
    """Hand the heap's free memory back to the system; whether any was."""
    malloc_trim = _malloc_trim()
    return bool(malloc_trim is not None and malloc_trim(0))


def resident_bytes() -> int:
    """This process's resident memory (bytes, from /proc/self/statm; 0 where there is none)."""
    try:
        with open("/proc/self/statm", "rb") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


class Trimmer:
    """:func:`trim` once resident memory grew ``threshold_mb`` past its mark (the last trim)."""

    def __init__(self, threshold_mb: float = 16.0) -> None:
        self.threshold = round(threshold_mb * 1024 * 1024)
        self.mark = resident_bytes()
        self.trims = 0

    def maybe_trim(self) -> bool:
        """Trim if memory grew past the mark; whether it did."""
        if resident_bytes() - self.mark < self.threshold:
            return False
        trim()
        self.trims += 1
        self.mark = resident_bytes()
        return True
