"""Frame folders: grey PNGs plus ``frames.csv``, one format for real and simulated captures.

``frames.csv`` has at least the columns ``file, camera, bracket, timestamp_ns, exposure_s,
current_ma``; calibration sets add ``distance_m``; any further column is kept as text in
``FrameRecord.extra``. Frames that share ``camera`` and ``bracket`` form one measurement.

Every malformed input raises :class:`FrameFolderError` whose message names the file, the
line and the column.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType

import cv2
import numpy as np

from space.errors import FrameFolderError

CSV_NAME = "frames.csv"
REQUIRED_COLUMNS = ("file", "camera", "bracket", "timestamp_ns", "exposure_s", "current_ma")
KNOWN_COLUMNS = (*REQUIRED_COLUMNS, "distance_m")
EXPOSURE_MATCH_REL = 0.02


def same_exposure(a_s: float, b_s: float) -> bool:
    """Whether two exposures name the same setting (cameras round and offset them slightly)."""
    return abs(a_s - b_s) <= max(1e-6, EXPOSURE_MATCH_REL * min(a_s, b_s))


@dataclass(frozen=True)
class FrameRecord:
    """One row of ``frames.csv``: an image and the conditions it was captured under."""

    file: str
    camera: str
    bracket: int
    timestamp_ns: int
    exposure_s: float
    current_ma: float
    distance_m: float | None = None
    extra: Mapping[str, str] = field(default_factory=lambda: MappingProxyType({}))
    line: int = 0


def load_grey(path: Path) -> np.ndarray:
    """Read an image as a 2D grey array of its own bit depth (uint8 or uint16).

    Colour images are converted to grey (ITU-R BT.601 weights, OpenCV's ``COLOR_BGR2GRAY``).
    """
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise FrameFolderError(f"{path}: image cannot be read")
    if image.dtype not in (np.uint8, np.uint16):
        raise FrameFolderError(f"{path}: pixel type {image.dtype} is not 8 or 16 bit")
    if image.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        image = cv2.cvtColor(image, code)
    return image


def bits_of(image: np.ndarray) -> int:
    """Bit depth of an image container: 8 for uint8, 16 for uint16."""
    return 8 * image.dtype.itemsize


class FrameFolder:
    """A validated frame folder. Construct with :func:`read_frame_folder`."""

    def __init__(self, path: Path, records: tuple[FrameRecord, ...]) -> None:
        self.path = path
        self.records = records
        self._shapes: dict[str, tuple[tuple[int, ...], np.dtype]] = {}

    def __len__(self) -> int:
        return len(self.records)

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(r.camera for r in self.records))

    def brackets(self, camera: str | None = None) -> dict[tuple[str, int], list[FrameRecord]]:
        """Frames grouped by ``(camera, bracket)``, in file order, each sorted by exposure."""
        groups: dict[tuple[str, int], list[FrameRecord]] = {}
        for r in self.records:
            if camera is None or r.camera == camera:
                groups.setdefault((r.camera, r.bracket), []).append(r)
        for frames in groups.values():
            frames.sort(key=lambda r: r.exposure_s)
        return groups

    def check_reference(self, reference_exposure_s: float) -> None:
        """Raise unless every bracket has a frame at ``reference_exposure_s``."""
        for (camera, bracket), frames in self.brackets().items():
            if not any(same_exposure(r.exposure_s, reference_exposure_s) for r in frames):
                got = ", ".join(f"{r.exposure_s:g}" for r in frames)
                raise FrameFolderError(
                    f"{self.path / CSV_NAME}: bracket {bracket} of camera {camera!r} has no frame "
                    f"at the reference exposure {reference_exposure_s:g} s (has {got})"
                )

    def load(self, record: FrameRecord) -> np.ndarray:
        """The record's image; all images of one camera must share size and bit depth."""
        image = load_grey(self.path / record.file)
        seen = self._shapes.setdefault(record.camera, (image.shape, image.dtype))
        if (image.shape, image.dtype) != seen:
            h, w = image.shape
            raise FrameFolderError(
                f"{self.path / CSV_NAME} line {record.line}: image {record.file!r} is {w}x{h} "
                f"{bits_of(image)}-bit, other images of camera {record.camera!r} are "
                f"{seen[0][1]}x{seen[0][0]} {8 * seen[1].itemsize}-bit"
            )
        return image

    def images(self, records: list[FrameRecord]) -> Iterator[tuple[FrameRecord, np.ndarray]]:
        for r in records:
            yield r, self.load(r)


def _parse(value: str, kind: type, where: str, column: str, positive: bool = False):
    text = value.strip()
    try:
        number = int(text) if kind is int else float(text)
    except ValueError:
        raise FrameFolderError(f"{where}, column {column}: {text!r} is not a number") from None
    if kind is float and not math.isfinite(number):
        raise FrameFolderError(f"{where}, column {column}: {text!r} is not finite")
    if positive and number <= 0:
        raise FrameFolderError(f"{where}, column {column}: {text!r} is not positive")
    return number


def read_frame_folder(path: str | Path) -> FrameFolder:
    """Read and validate ``path/frames.csv``; images are checked to exist, loaded on demand."""
    folder = Path(path)
    csv_path = folder / CSV_NAME
    if not folder.is_dir():
        raise FrameFolderError(f"{folder}: not a folder")
    if not csv_path.is_file():
        raise FrameFolderError(f"{csv_path}: missing")
    try:
        records = _read_records(folder, csv_path)
    except UnicodeDecodeError as exc:
        where = f"{exc.reason} at byte {exc.start}"
        raise FrameFolderError(f"{csv_path}: not UTF-8 text ({where})") from None
    except csv.Error as exc:
        raise FrameFolderError(f"{csv_path}: not CSV ({exc})") from None
    if not records:
        raise FrameFolderError(f"{csv_path}: no frames")
    return FrameFolder(folder, tuple(records))


def _read_records(folder: Path, csv_path: Path) -> list[FrameRecord]:
    """The rows of ``frames.csv``, each checked (see :func:`read_frame_folder`)."""
    with csv_path.open(newline="", encoding="utf-8") as handle:
        reader = csv.DictReader(handle)
        header = [c.strip() for c in (reader.fieldnames or [])]
        missing = [c for c in REQUIRED_COLUMNS if c not in header]
        if missing:
            raise FrameFolderError(f"{csv_path}: missing column(s) {', '.join(missing)}")
        reader.fieldnames = header
        records = []
        for row in reader:
            line = reader.line_num
            where = f"{csv_path} line {line}"
            if None in row or any(row.get(c) is None for c in REQUIRED_COLUMNS):
                raise FrameFolderError(f"{where}: has {len(row)} fields, header has {len(header)}")
            name = row["file"].strip()
            if not name:
                raise FrameFolderError(f"{where}, column file: empty")
            if not (folder / name).is_file():
                raise FrameFolderError(f"{where}, column file: image {name!r} does not exist")
            camera = row["camera"].strip()
            if not camera:
                raise FrameFolderError(f"{where}, column camera: empty")
            distance = row.get("distance_m")
            records.append(
                FrameRecord(
                    file=name,
                    camera=camera,
                    bracket=_parse(row["bracket"], int, where, "bracket"),
                    timestamp_ns=_parse(row["timestamp_ns"], int, where, "timestamp_ns"),
                    exposure_s=_parse(row["exposure_s"], float, where, "exposure_s", True),
                    current_ma=_parse(row["current_ma"], float, where, "current_ma"),
                    distance_m=(
                        _parse(distance, float, where, "distance_m", True)
                        if distance not in (None, "")
                        else None
                    ),
                    extra=MappingProxyType(
                        {k: v for k, v in row.items() if k not in KNOWN_COLUMNS}
                    ),
                    line=line,
                )
            )
    return records


def check_new_frame(
    where: str, image: np.ndarray, extra: Mapping[str, object], columns: tuple[str, ...]
) -> None:
    """Refuse a frame a folder cannot hold: not 2D uint8/uint16, or an undeclared column."""
    if image.ndim != 2 or image.dtype not in (np.uint8, np.uint16):
        raise FrameFolderError(
            f"{where}: frames must be 2D uint8 or uint16, got {image.dtype} {image.shape}"
        )
    unknown = set(extra) - set(columns)
    if unknown:
        raise FrameFolderError(f"{where}: undeclared column(s) {', '.join(sorted(unknown))}")


class FrameFolderWriter:
    """Write a frame folder: ``add()`` each image, ``close()`` (or leave the ``with``) to finish.

    Each row is flushed to ``frames.csv`` as it is added, so an interrupted capture still
    leaves a readable folder.
    """

    def __init__(self, path: str | Path, extra_columns: tuple[str, ...] = ()) -> None:
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self.columns = (*KNOWN_COLUMNS, *extra_columns)
        self._count = 0
        self._handle = (self.path / CSV_NAME).open("w", newline="")
        self._writer = csv.DictWriter(self._handle, fieldnames=self.columns, restval="")
        self._writer.writeheader()
        self._handle.flush()

    def __enter__(self) -> FrameFolderWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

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
        """Write ``image`` (2D uint8 or uint16) as PNG and record it; returns the file name."""
        check_new_frame(str(self.path), image, extra, self.columns)
        name = f"{camera}_{bracket:06d}_{self._count:06d}.png"
        if not cv2.imwrite(str(self.path / name), image):
            raise FrameFolderError(f"{self.path / name}: cannot be written")
        row = {
            "file": name,
            "camera": camera,
            "bracket": str(int(bracket)),
            "timestamp_ns": str(int(timestamp_ns)),
            "exposure_s": repr(float(exposure_s)),
            "current_ma": repr(float(current_ma)),
            "distance_m": "" if distance_m is None else repr(float(distance_m)),
        }
        row.update({k: str(v) for k, v in extra.items()})
        self._writer.writerow(row)
        self._handle.flush()
        self._count += 1
        return name

    def close(self) -> None:
        if not self._handle.closed:
            self._handle.close()
