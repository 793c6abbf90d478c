"""Giving the C heap's free memory back after a flood, and not keeping large payloads in it.

What a node receives is decoded and freed, but glibc's malloc keeps freed memory in its heap for
reuse, and a flood of megabyte payloads leaves tens of MB resident that the node will never
use again. Measured on the garbage flood of ``space bench faults`` (malformed messages of up to
4 MB on every key), in one process: Python's own objects (``tracemalloc``) grew 4.5 MB, the
main heap 36 MB, of which ``malloc_trim`` gave back 21 MB. ``malloc_trim`` walks the whole
heap holding the allocator's lock (8-30 ms measured at some 200 MB resident), so
:class:`Trimmer` calls it only once resident memory has grown ``threshold_mb`` (4 MB) since the
last time, and once more a second after that (what the rest of a flood freed): a room running
normally never pays for it.

Most of what stayed was not in the main heap but in the arenas glibc gives each thread (Zenoh's
receiving threads make the payloads' Python bytes): glibc serves an allocation of 128 kB or more
with its own ``mmap``, given back on ``free``, but raises that threshold to the size of each such
block freed (up to 32 MB), so after one payload of 4 MB every payload below that is carved from
the arenas, which small live allocations then keep from shrinking. :func:`fix_mmap_threshold`
pins the threshold at glibc's initial 128 kB (``mallopt(M_MMAP_THRESHOLD)``, which also turns
the raising off); measured on the same flood (30 000 messages a key, nodes as processes): the
fusion node's growth 16 MB -> 1.4 MB, the recorder's 30 MB -> 16 MB. A room's own messages are
some kB (an observation of a hundred spots some 30 kB), far below it, so normal running does not
change. Nothing happens where the C library is not glibc.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os
import time

M_MMAP_THRESHOLD = -3  # glibc's malloc.h
MMAP_THRESHOLD_BYTES = 128 * 1024  # glibc's initial threshold


@functools.cache
def _libc_function(name: str):
    library = ctypes.util.find_library("c")
    try:
        return None if library is None else getattr(ctypes.CDLL(library), name)
    except (OSError, AttributeError):
        return None


def fix_mmap_threshold(threshold_bytes: int = MMAP_THRESHOLD_BYTES) -> bool:
    """Serve allocations of ``threshold_bytes`` or more with their own mapping, given back when
    freed, from now on in every thread (see the module notes); whether the C library took it."""
    mallopt = _libc_function("mallopt")
    return bool(mallopt is not None and mallopt(M_MMAP_THRESHOLD, int(threshold_bytes)) == 1)


def trim() -> bool:
    """Hand the heap's free memory back to the system; whether any was."""
    malloc_trim = _libc_function("malloc_trim")
    return bool(malloc_trim is not None and malloc_trim(0))


def resident_bytes() -> int:
    """This process's resident memory (bytes, from /proc/self/statm; 0 where there is none)."""
    try:
        with open("/proc/self/statm", "rb") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


class Trimmer:
    """:func:`trim` once resident memory grew ``threshold_mb`` past its mark (the last trim), and
    once more ``again_s`` (wall time) after such a trim: one made in the middle of a flood
    leaves what the rest of the flood frees, and a node that went quiet then gives it back."""

    def __init__(self, threshold_mb: float = 4.0, again_s: float = 1.0) -> None:
        self.threshold = round(threshold_mb * 1024 * 1024)
        self.again_s = again_s
        self.mark = resident_bytes()
        self.trims = 0
        self._again_at: float | None = None

    def maybe_trim(self) -> bool:
        """Trim if memory grew past the mark, or a trim's follow-up is due; whether it did."""
        grown = resident_bytes() - self.mark >= self.threshold
        follow_up = self._again_at is not None and time.monotonic() >= self._again_at
        if not (grown or follow_up):
            return False
        trim()
        self.trims += 1
        self.mark = resident_bytes()
        self._again_at = time.monotonic() + self.again_s if grown else None
        return True
