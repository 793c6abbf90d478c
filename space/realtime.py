"""Real-time scheduling for a latency-critical node (Linux ``SCHED_FIFO``).

A node that turns each message into another within a millisecond or two shares its machine
with camera nodes, viewers and whatever else runs there; at normal priority a woken thread may
wait for a core behind them for milliseconds. Under ``SCHED_FIFO`` it runs as soon as it is
woken, ahead of every normal thread (the kernel still keeps 5 % of each second for those, so a
runaway real-time thread cannot lock the machine up). Threads inherit the policy of the thread
that starts them, so a node asks for it before it opens its Zenoh session: the session's
threads, which run the subscriber callbacks, then have it too.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

from space.errors import ConfigError

MAX_PRIORITY = 99


def check_priority(priority: int, name: str = "--realtime-priority") -> int:
    """``priority`` when it is one (0 to 99); ConfigError naming ``name`` otherwise."""
    if not 0 <= priority <= MAX_PRIORITY:
        raise ConfigError(f"{name} must be 0 to {MAX_PRIORITY}, got {priority}")
    return priority


def use_realtime_priority(priority: int) -> str | None:
    """Run the calling thread, and the threads it starts from now on, under ``SCHED_FIFO`` at
    ``priority`` (1-99; 0 puts it back under normal scheduling). Returns None when done, or
    one line saying why it could not be (not permitted, not Linux); nothing changes then."""
    if not 0 <= priority <= MAX_PRIORITY:
        raise ValueError(f"real-time priority must be 0 to {MAX_PRIORITY}, got {priority}")
    if not hasattr(os, "sched_setscheduler"):
        return "real-time scheduling is not available on this platform"
    policy = os.SCHED_FIFO if priority > 0 else os.SCHED_OTHER
    try:
        os.sched_setscheduler(0, policy, os.sched_param(priority))
    except OSError as exc:
        what = f"SCHED_FIFO priority {priority}" if priority else "normal scheduling"
        return (
            f"cannot use {what}: {exc.strerror} (needs root, CAP_SYS_NICE or an RTPRIO "
            "limit that high)"
        )
    return None


@contextlib.contextmanager
def realtime_priority(priority: int) -> Iterator[str | None]:
    """Inside, the calling thread runs under ``SCHED_FIFO`` at ``priority`` (0: as it was), and
    so do the threads it starts there, which keep it; on leaving, the calling thread goes back
    to the scheduling it had. Yields None, or why ``priority`` could not be had (see
    :func:`use_realtime_priority`; nothing changes then)."""
    if priority <= 0:
        yield None
        return
    before = (
        (os.sched_getscheduler(0), os.sched_getparam(0)) if hasattr(os, "sched_getparam") else None
    )
    problem = use_realtime_priority(priority)
    try:
        yield problem
    finally:
        if problem is None and before is not None:
            os.sched_setscheduler(0, *before)


def current_scheduling() -> str:
    """The calling thread's scheduling as one word and priority, e.g. ``SCHED_FIFO 10``."""
    if not hasattr(os, "sched_getscheduler"):
        return "normal"
    policy = os.sched_getscheduler(0)
    if policy == os.SCHED_FIFO:
        return f"SCHED_FIFO {os.sched_getparam(0).sched_priority}"
    return "normal"
