"""What the machine's CPUs did while a bench ran, from the kernel's counters (``/proc/stat``).

On a virtual machine the hypervisor may run other guests on the CPUs this one thinks it has:
the time it takes them is *steal*. A latency measured while the CPUs were half stolen is not
the same figure as one measured on a quiet machine, and the fusion bench's legs can meet
different spells of it, so the bench says, beside each leg, what share of the machine's CPU
time was stolen, spent idle, or used (by anything on the machine) while it ran.
"""

from __future__ import annotations

from pathlib import Path

FIELDS = ("user", "nice", "system", "idle", "iowait", "irq", "softirq", "steal")
PROC_STAT = Path("/proc/stat")


def cpu_times(path: Path = PROC_STAT) -> tuple[int, ...] | None:
    """The machine's CPU time so far in each of ``FIELDS`` (clock ticks, every CPU summed);
    None where the kernel does not say (no ``/proc/stat``, or another format)."""
    try:
        with open(path, encoding="ascii") as f:
            first = f.readline().split()
    except (OSError, UnicodeDecodeError):
        return None
    if len(first) < 1 + len(FIELDS) or first[0] != "cpu":
        return None
    try:
        return tuple(int(v) for v in first[1 : 1 + len(FIELDS)])
    except ValueError:
        return None


def cpu_shares(
    spans: list[tuple[tuple[int, ...] | None, tuple[int, ...] | None]],
) -> dict[str, float] | None:
    """Over the (before, after) ``cpu_times`` of one or more stretches of time together: the
    share of the CPU time that was ``steal``, ``idle`` (idle and waiting for I/O) and
    ``busy`` (the rest: used by this guest); None when none of them could be read."""
    total = [0] * len(FIELDS)
    for before, after in spans:
        if before is None or after is None:
            continue
        for i, (a, b) in enumerate(zip(before, after, strict=True)):
            total[i] += b - a
    ticks = sum(total)
    if ticks <= 0:
        return None
    by_name = dict(zip(FIELDS, total, strict=True))
    steal = by_name["steal"] / ticks
    idle = (by_name["idle"] + by_name["iowait"]) / ticks
    return {"steal": steal, "idle": idle, "busy": max(0.0, 1.0 - steal - idle)}
