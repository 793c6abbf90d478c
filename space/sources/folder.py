"""The frame-folder source: recorded (or simulated) captures replayed through the node's path.

A frame folder (``space.frames``: ``frames.csv`` plus grey PNGs) holds brackets; this source
replays one camera's brackets in file order. ``capture_bracket(exposures)`` returns the
recorded frames of the next bracket at those exposures (``same_exposure`` matching), with the
exposures and timestamps recorded; a bracket without a frame at one of them is a gap and an
error naming the bracket. Frames of a bracket at other exposures are ignored. Single
``capture(exposure_s)`` calls walk the same way: a bracket's frames are taken at most once,
and asking again for an exposure already taken moves on to the next bracket. After the last
bracket the source raises :class:`SourceExhausted` unless ``loop``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from space.errors import FrameFolderError
from space.frames import CSV_NAME, FrameFolder, FrameRecord, read_frame_folder, same_exposure
from space.sources.base import (
    Capture,
    FrameSource,
    SourceError,
    SourceExhausted,
    check_exposure,
    check_image,
)


class FolderFrameSource(FrameSource):
    """Camera ``camera_id``'s brackets of the frame folder at ``path``; a folder holding one
    camera's frames is replayed whatever that camera is called. ``resolution_px`` (W, H):
    frames of another size are an error."""

    controls_exposure = False

    def __init__(
        self,
        path: str | Path,
        camera_id: str,
        *,
        loop: bool = False,
        resolution_px: tuple[int, int] | None = None,
    ) -> None:
        self.path = Path(path)
        self.camera_id = camera_id
        self.loop = loop
        self.resolution_px = resolution_px
        self._folder: FrameFolder | None = None
        self._brackets: list[tuple[int, list[FrameRecord]]] = []
        self._next = 0
        self._current: tuple[int, list[FrameRecord]] | None = None
        self._taken: set[int] = set()

    def describe(self) -> str:
        return f"frame folder {self.path} (camera {self.camera_id})"

    def open(self) -> None:
        if self._folder is not None:
            return
        try:
            folder = read_frame_folder(self.path)
        except FrameFolderError as exc:
            raise SourceError(str(exc)) from None
        camera = self.camera_id
        if camera not in folder.cameras:
            if len(folder.cameras) != 1:
                raise SourceError(
                    f"{self.path / CSV_NAME}: no frames of camera {camera!r} "
                    f"(cameras: {', '.join(folder.cameras)})"
                )
            camera = folder.cameras[0]
        groups = folder.brackets(camera)
        self._brackets = [(bracket, records) for (_, bracket), records in groups.items()]
        self._folder = folder
        self._next = 0
        self._current = None

    def close(self) -> None:
        self._folder = None

    def _advance(self) -> tuple[int, list[FrameRecord]]:
        if self._next >= len(self._brackets):
            if not self.loop:
                raise SourceExhausted(f"{self.describe()}: all {len(self._brackets)} brackets read")
            self._next = 0
        self._current = self._brackets[self._next]
        self._next += 1
        self._taken = set()
        return self._current

    def _find(self, bracket: int, records: list[FrameRecord], exposure_s: float) -> int:
        for index, record in enumerate(records):
            if same_exposure(record.exposure_s, exposure_s):
                return index
        have = ", ".join(f"{r.exposure_s * 1e3:g}" for r in records)
        raise SourceError(
            f"{self.path / CSV_NAME}: bracket {bracket} of camera {records[0].camera!r} has no "
            f"frame at {exposure_s * 1e3:g} ms (has {have} ms)"
        )

    def _load(self, record: FrameRecord) -> Capture:
        assert self._folder is not None
        try:
            image = self._folder.load(record)
        except FrameFolderError as exc:
            raise SourceError(str(exc)) from None
        what = f"{self.path / CSV_NAME} line {record.line} ({record.file})"
        check_image(image, self.resolution_px, what)
        return Capture(image, record.timestamp_ns, record.exposure_s)

    def _require_open(self) -> None:
        if self._folder is None:
            raise SourceError(f"{self.describe()}: capture before open")

    def capture(self, exposure_s: float) -> Capture:
        self._require_open()
        exposure = check_exposure(exposure_s, self.describe())
        current = self._current or self._advance()
        index = self._find(current[0], current[1], exposure)
        if index in self._taken:
            current = self._advance()
            index = self._find(current[0], current[1], exposure)
        self._taken.add(index)
        return self._load(current[1][index])

    def capture_bracket(self, exposures_s: Sequence[float]) -> list[Capture]:
        self._require_open()
        exposures = [check_exposure(t, self.describe()) for t in exposures_s]
        bracket, records = self._advance()
        indices = [self._find(bracket, records, t) for t in exposures]
        self._taken = set(indices)
        return [self._load(records[i]) for i in indices]
