"""Frame folders kept in memory: the same records and ``load()`` as a folder on disk, without
the PNG round trip (which costs more than rendering a simulated frame).

:class:`MemoryFolderWriter` has :class:`space.frames.FrameFolderWriter`'s ``add()``;
``folder()`` returns a :class:`space.frames.FrameFolder` whose images live in memory, so
every procedure that reads frame folders reads these unchanged.
"""

from __future__ import annotations

from pathlib import Path
from types import MappingProxyType

import numpy as np

from space.errors import FrameFolderError
from space.frames import KNOWN_COLUMNS, FrameFolder, FrameRecord, check_new_frame


class MemoryFrameFolder(FrameFolder):
    """A :class:`FrameFolder` whose images are held in a dict by file name."""

    def __init__(self, name: str, records: tuple[FrameRecord, ...], images: dict[str, np.ndarray]):
        super().__init__(Path(f"<memory:{name}>"), records)
        self._images = images

    def load(self, record: FrameRecord) -> np.ndarray:
        return self._images[record.file]


class MemoryFolderWriter:
    """Collect frames like :class:`FrameFolderWriter` does; ``folder()`` gives them back."""

    def __init__(self, name: str = "frames", extra_columns: tuple[str, ...] = ()) -> None:
        self.name = name
        self.columns = (*KNOWN_COLUMNS, *extra_columns)
        self._records: list[FrameRecord] = []
        self._images: dict[str, np.ndarray] = {}

    def __enter__(self) -> MemoryFolderWriter:
        return self

    def __exit__(self, *exc) -> None:
        return None

    def add(
        self,
        image: np.ndarray,
        *,
        camera: str,
        bracket: int,
        timestamp_ns: int,
        exposure_s: float,
        current_ma: float,
        distance_m: float | None = None,
        **extra: object,
    ) -> str:
        check_new_frame(self.name, image, extra, self.columns)
        name = f"{camera}_{bracket:06d}_{len(self._records):06d}.png"
        self._images[name] = image
        self._records.append(
            FrameRecord(
                file=name,
                camera=camera,
                bracket=int(bracket),
                timestamp_ns=int(timestamp_ns),
                exposure_s=float(exposure_s),
                current_ma=float(current_ma),
                distance_m=None if distance_m is None else float(distance_m),
                extra=MappingProxyType({k: str(v) for k, v in extra.items()}),
                line=len(self._records) + 2,
            )
        )
        return name

    def folder(self) -> MemoryFrameFolder:
        if not self._records:
            raise FrameFolderError(f"{self.name}: no frames")
        return MemoryFrameFolder(self.name, tuple(self._records), dict(self._images))
