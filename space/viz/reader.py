"""Reading a recording back: the raw messages in the order the recorder received them, the
configuration files it keeps, and what was drawn as 3D points; a file whose writer was killed
is read up to its last complete message.
"""

from __future__ import annotations

import logging
import os
import tempfile
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pyarrow as pa
from rerun.chunk import RrdReader

from space.messages import MessageError, parse_key
from space.viz.names import CAPTURE_TIMELINE, CONFIG_ROOT, RAW_ROOT, SEQUENCE_TIMELINE, VizError
from space.viz.writer import finalise_rrd

log = logging.getLogger(__name__)


class RawMessage(NamedTuple):
    """One message as the recorder received it: arrival ``sequence``, ``key``, ``payload``,
    ``received_ns`` (recorder clock) and ``timestamp_ns`` (capture time, None if unknown)."""

    sequence: int
    key: str
    payload: bytes
    received_ns: int
    timestamp_ns: int | None


def _chunks(path: Path, content: str) -> list[Any]:
    with warnings.catch_warnings():
        # Files without a footer (the recorder's while it runs) are read by a full scan.
        warnings.filterwarnings("ignore", message="RRD file has no footer")
        return list(RrdReader(path).stream().filter(content=content))


def _read_chunks(path: str | os.PathLike[str], content: str) -> list[Any]:
    """Chunks under ``content``; a file whose writer was killed mid-message is read up to
    its last complete message (through a repaired copy)."""
    path = Path(path)
    if not path.is_file():
        raise VizError(f"{path}: recording does not exist")
    try:
        return _chunks(path, content)
    except (RuntimeError, ValueError, OSError) as first:
        log.warning("%s: %s; reading what is complete", path, first)
        with tempfile.TemporaryDirectory() as tmp:
            copy = Path(tmp) / path.name
            copy.write_bytes(path.read_bytes())
            try:
                finalise_rrd(copy)
                return _chunks(copy, content)
            except (RuntimeError, ValueError, OSError, VizError) as exc:
                raise VizError(f"{path}: not a readable recording: {exc}") from None


def _values(column: pa.Array) -> list[Any]:
    if pa.types.is_timestamp(column.type) or pa.types.is_duration(column.type):
        column = column.cast(pa.int64())
    return column.to_pylist()


def _rows(path: str | os.PathLike[str], content: str, fields: Sequence[str]) -> list[dict]:
    """Rows logged under ``content`` that have every one of ``fields``, with their
    timelines; a row's components may lie in several chunks (they are joined on its row id).
    Single-element component lists are unwrapped."""
    rows: dict[bytes, dict[str, Any]] = {}
    for chunk in _read_chunks(path, content):
        batch = chunk.to_record_batch()
        names = batch.schema.names
        ids = batch.column(names[0]).to_pylist()  # rerun.controls.RowId comes first
        for name in names[1:]:
            for row_id, value in zip(ids, _values(batch.column(name)), strict=True):
                if isinstance(value, list) and len(value) == 1:
                    value = value[0]
                if value is not None:
                    rows.setdefault(row_id, {})[name] = value
    return [row for row in rows.values() if all(f in row for f in fields)]


def read_raw(path: str | os.PathLike[str]) -> list[RawMessage]:
    """Every raw message of a recording, in the order the recorder received them."""
    fields = (SEQUENCE_TIMELINE, "key", "payload", "received_ns")
    out = [
        RawMessage(
            row[SEQUENCE_TIMELINE],
            row["key"],
            row["payload"].encode("utf-8"),
            row["received_ns"],
            row.get(CAPTURE_TIMELINE),
        )
        for row in _rows(path, f"/{RAW_ROOT}/**", fields)
    ]
    out.sort(key=lambda m: m.sequence)
    return out


def read_config(path: str | os.PathLike[str]) -> dict[str, str]:
    """The files a recording keeps (``room.toml``, ``calibration/<camera>.toml``) -> text."""
    return {row["file"]: row["text"] for row in _rows(path, f"/{CONFIG_ROOT}/**", ("file", "text"))}


def read_points3d(
    path: str | os.PathLike[str], entity: str
) -> list[tuple[int, int | None, np.ndarray]]:
    """What was drawn as ``Points3D`` at ``entity``: (sequence, capture time ns, (N, 3) m)."""
    key = "Points3D:positions"
    out = [
        (
            row[SEQUENCE_TIMELINE],
            row.get(CAPTURE_TIMELINE),
            np.asarray(row[key], dtype=np.float64).reshape(-1, 3),
        )
        for row in _rows(path, entity, (SEQUENCE_TIMELINE, key))
    ]
    out.sort(key=lambda item: item[0])
    return out


def iter_raw(messages: Sequence[RawMessage], kinds: Sequence[str]) -> Iterator[RawMessage]:
    """The messages whose key is of one of ``kinds`` (see ``space.messages.parse_key``)."""
    for msg in messages:
        try:
            if parse_key(msg.key).kind in kinds:
                yield msg
        except MessageError:
            continue
