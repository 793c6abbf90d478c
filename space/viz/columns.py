"""Rows logged in batches with ``send_columns`` on the recording's two timelines (the arrival
sequence and the capture time), since a log call per row costs about 20 times more.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import rerun as rr

from space.viz.names import CAPTURE_TIMELINE, SEQUENCE_TIMELINE

_EPOCH_CLOCK_NS = 10**18  # timestamps after 2001-09-09 are on an epoch clock


class _Rows:
    """One entity's temporal rows of one archetype, waiting to be sent as columns."""

    def __init__(self, archetype: Any) -> None:
        self.archetype = archetype
        self.sequence: list[int] = []
        self.capture_ns: list[int] = []
        self.lengths: list[int] = []
        self.values: dict[str, list[Any]] = {}


class Columns:
    """Rows sent in batches with ``send_columns`` (a log call per row costs ~20 times more).

    Each row has its arrival sequence, a capture time or none, and ``length`` instances of
    each component given. The capture timeline is a timestamp on an epoch clock and a duration
    on a simulated clock starting near zero, decided by the first capture time seen.
    """

    def __init__(self, rec: rr.RecordingStream) -> None:
        self.rec = rec
        self.buffers: dict[tuple[str, bool], _Rows] = {}
        self.rows = 0
        self.duration_clock: bool | None = None

    def capture_kind(self, t_ns: int) -> str:
        if self.duration_clock is None:
            self.duration_clock = t_ns < _EPOCH_CLOCK_NS
        return "duration" if self.duration_clock else "timestamp"

    def add(
        self,
        entity: str,
        archetype: Any,
        sequence: int,
        capture_ns: int | None,
        length: int = 1,
        **values: Sequence[Any],
    ) -> None:
        timed = capture_ns is not None
        rows = self.buffers.get((entity, timed))
        if rows is None:
            rows = self.buffers[entity, timed] = _Rows(archetype)
        rows.sequence.append(sequence)
        if timed:
            self.capture_kind(capture_ns)
            rows.capture_ns.append(capture_ns)
        rows.lengths.append(length)
        for name, items in values.items():
            rows.values.setdefault(name, []).extend(items)
        self.rows += 1

    def send(self) -> None:
        for (entity, timed), rows in self.buffers.items():
            indexes = [rr.TimeColumn(SEQUENCE_TIMELINE, sequence=rows.sequence)]
            if timed:
                unit = "timedelta64[ns]" if self.duration_clock else "datetime64[ns]"
                kind = "duration" if self.duration_clock else "timestamp"
                stamps = np.array(rows.capture_ns, dtype=np.int64).astype(unit)
                indexes.append(rr.TimeColumn(CAPTURE_TIMELINE, **{kind: stamps}))
            columns = rows.archetype.columns(**rows.values)
            if any(n != 1 for n in rows.lengths):
                columns = columns.partition(rows.lengths)
            self.rec.send_columns(entity, indexes=indexes, columns=columns)
        self.buffers.clear()
        self.rows = 0
