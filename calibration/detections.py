"""Detections another tool already made, as input to the survey and wand-free methods.

Three readers, one result (a list of :class:`Detection`, each remembering where it was read):

- :func:`read_detections`: the product's CSV, ``camera,point,u_px,v_px`` and optionally
  ``frame`` and ``timestamp_ns``: one row per camera and point (a surveyed point's or tag's
  name for the survey method, one IRED position per ``frame`` for the wand-free one);
- :func:`read_mcsc`: a MultiCamSelfCal folder, the format multi-camera self-calibration and
  the Braid/flydra trackers write for one bright point waved through the room —
  ``points.dat`` (3 rows per camera: u, v, 1 per frame, NaN where unseen), ``IdMat.dat``
  (1 row per camera: 1 where seen), ``Res.dat`` (width height per camera) and
  ``camera_order.txt`` (camera names, one a line);
- :func:`read_braid_apriltags`: an AprilTag detection CSV of Strand Camera / Braid's
  ``braid-april-cal`` (a YAML header naming the camera, then ``frame,id,…,h02,…,h12,…``; the
  tag centre is (h02, h12)).

Pixel positions are distorted image pixels, as the camera delivered them.
:func:`as_observations` turns a wand-free session's detections into the spot observations the
wand-free method takes (without slopes: no radiometric ranges, so its scale comes from floor
marks or a known distance).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from space.calibration.observe import SpotObservation
from space.errors import CalibrationError

COLUMNS = ("camera", "point", "u_px", "v_px")
OPTIONAL = ("frame", "timestamp_ns")


@dataclass(frozen=True)
class Detection:
    """One camera's pixel of one point (px); ``where``: file and line it came from."""

    camera: str
    point: str
    u_px: float
    v_px: float
    frame: int | None = None
    timestamp_ns: int | None = None
    where: str = ""


def _open(path: Path, what: str):
    try:
        return path.open(newline="", encoding="utf-8")
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read the {what} ({exc.strerror or exc})") from None


def _number(text: str | None, where: str, column: str) -> float:
    try:
        value = float(text or "")
    except ValueError:
        raise CalibrationError(f"{where}: {column} {text!r} is not a number") from None
    if not math.isfinite(value):
        raise CalibrationError(f"{where}: {column} is not finite")
    return value


def _integer(text: str | None, where: str, column: str) -> int | None:
    if text is None or not text.strip():
        return None
    try:
        return int(text)
    except ValueError:
        raise CalibrationError(f"{where}: {column} {text!r} is not an integer") from None


def read_detections(path: str | Path) -> list[Detection]:
    """The product's detections CSV -> detections; one-line errors naming file and line."""
    p = Path(path)
    out: list[Detection] = []
    with _open(p, "detections") as handle:
        reader = csv.DictReader(handle)
        missing = [c for c in COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise CalibrationError(
                f"{p}: detections lack column(s) {', '.join(missing)} (need "
                f"{','.join(COLUMNS)}, optionally {','.join(OPTIONAL)})"
            )
        for row in reader:
            where = f"{p} line {reader.line_num}"
            camera = (row["camera"] or "").strip()
            point = (row["point"] or "").strip()
            if not camera or not point:
                raise CalibrationError(f"{where}: empty {'camera' if not camera else 'point'}")
            out.append(
                Detection(
                    camera, point, _number(row["u_px"], where, "u_px"),
                    _number(row["v_px"], where, "v_px"),
                    _integer(row.get("frame"), where, "frame"),
                    _integer(row.get("timestamp_ns"), where, "timestamp_ns"), where,
                )
            )  # fmt: skip
    if not out:
        raise CalibrationError(f"{p}: the detections file has no rows")
    return out


def write_detections(path: str | Path, detections: Iterable[Detection]) -> Path:
    """Write detections as the product's CSV (frame and timestamp_ns when known)."""
    p = Path(path)
    with p.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow([*COLUMNS, *OPTIONAL])
        for d in detections:
            writer.writerow([d.camera, d.point, repr(d.u_px), repr(d.v_px),
                             "" if d.frame is None else d.frame,
                             "" if d.timestamp_ns is None else d.timestamp_ns])  # fmt: skip
    return p


def _matrix(path: Path) -> np.ndarray:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read ({exc.strerror or exc})") from None
    rows = []
    for n, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            rows.append([float(x) for x in line.split()])
        except ValueError:
            raise CalibrationError(f"{path} line {n}: not a row of numbers") from None
        if len(rows[-1]) != len(rows[0]):
            raise CalibrationError(
                f"{path} line {n}: {len(rows[-1])} values where line 1 has {len(rows[0])}"
            )
    if not rows:
        raise CalibrationError(f"{path}: empty")
    return np.array(rows)


@dataclass(frozen=True)
class McscFolder:
    """An MCSC folder read: ``cameras`` in file order, ``resolution_px`` per camera,
    the ``detections`` (point = frame index as text, frame set)."""

    cameras: tuple[str, ...]
    resolution_px: dict[str, tuple[int, int]]
    detections: list[Detection]


def read_mcsc(folder: str | Path, cameras: Sequence[str] | None = None) -> McscFolder:
    """A MultiCamSelfCal folder -> :class:`McscFolder`. ``cameras`` overrides (or replaces a
    missing) ``camera_order.txt``. Every file is checked against the others' shapes."""
    d = Path(folder)
    if not d.is_dir():
        raise CalibrationError(f"{d}: not an MCSC folder (points.dat, IdMat.dat, Res.dat)")
    for name in ("points.dat", "IdMat.dat", "Res.dat"):
        if not (d / name).is_file():
            raise CalibrationError(f"{d}: the MCSC folder has no {name}")
    points = _matrix(d / "points.dat")
    seen = _matrix(d / "IdMat.dat")
    res = _matrix(d / "Res.dat")
    n = seen.shape[0]
    if cameras is None:
        order = d / "camera_order.txt"
        if not order.is_file():
            raise CalibrationError(
                f"{d}: no camera_order.txt; name the {n} cameras in IdMat.dat's row order"
            )
        cameras = [line.strip() for line in order.read_text().splitlines() if line.strip()]
    cameras = tuple(cameras)
    if len(cameras) != n:
        raise CalibrationError(f"{d}: {len(cameras)} camera name(s) for the {n} rows of IdMat.dat")
    if len(set(cameras)) != n:
        raise CalibrationError(f"{d}: camera names repeat in camera_order.txt")
    if points.shape[0] not in (2 * n, 3 * n) or points.shape[1] != seen.shape[1]:
        raise CalibrationError(
            f"{d}: points.dat is {points.shape[0]}x{points.shape[1]}, IdMat.dat "
            f"{n}x{seen.shape[1]}: points.dat needs 3 rows (u, v, 1) per camera and one column "
            "per frame"
        )
    if res.shape != (n, 2):
        raise CalibrationError(f"{d}: Res.dat is {res.shape[0]}x{res.shape[1]}, needs {n}x2")
    rows = points.shape[0] // n
    detections = []
    for c, camera in enumerate(cameras):
        u, v = points[rows * c], points[rows * c + 1]
        for f in np.nonzero(seen[c] > 0.5)[0]:
            if not (math.isfinite(u[f]) and math.isfinite(v[f])):
                raise CalibrationError(
                    f"{d}/points.dat: camera {camera} frame {f}: IdMat.dat says seen but the "
                    "pixel is not finite"
                )
            detections.append(Detection(camera, str(int(f)), float(u[f]), float(v[f]), int(f),
                                        where=f"{d} camera {camera} frame {f}"))  # fmt: skip
    resolution = {c: (int(res[i, 0]), int(res[i, 1])) for i, c in enumerate(cameras)}
    return McscFolder(cameras, resolution, detections)


def read_braid_apriltags(path: str | Path) -> tuple[str, tuple[int, int], list[Detection]]:
    """A braid-april-cal detection CSV -> (camera name, (width, height) px, detections with
    point = tag id, frame and timestamp set)."""
    p = Path(path)
    header: dict[str, str] = {}
    with _open(p, "AprilTag detections") as handle:
        lines = handle.read().splitlines()
    body = []
    for line in lines:
        if line.startswith("#"):
            key, _, value = line[1:].strip().partition(":")
            header[key.strip()] = value.strip().strip('"')
        elif line.strip():
            body.append(line)
    try:
        camera = header["camera_name"]
        size = (int(header["camera_width_pixels"]), int(header["camera_height_pixels"]))
    except (KeyError, ValueError):
        raise CalibrationError(
            f"{p}: no camera_name, camera_width_pixels and camera_height_pixels in its header"
        ) from None
    reader = csv.DictReader(body)
    need = ("frame", "time_microseconds", "id", "h02", "h12")
    missing = [c for c in need if c not in (reader.fieldnames or [])]
    if missing:
        raise CalibrationError(f"{p}: AprilTag detections lack column(s) {', '.join(missing)}")
    out = []
    for n, row in enumerate(reader, start=2):
        where = f"{p} data row {n}"
        out.append(
            Detection(camera, str(_integer(row["id"], where, "id")),
                      _number(row["h02"], where, "h02"), _number(row["h12"], where, "h12"),
                      _integer(row["frame"], where, "frame"),
                      1000 * (_integer(row["time_microseconds"], where, "time_microseconds") or 0),
                      where)
        )  # fmt: skip
    return camera, size, out


def by_camera(detections: Iterable[Detection]) -> dict[str, list[Detection]]:
    """Detections grouped by camera, in first-seen order."""
    out: dict[str, list[Detection]] = {}
    for d in detections:
        out.setdefault(d.camera, []).append(d)
    return out


def as_observations(
    detections: Iterable[Detection],
    named: Iterable[str] = (),
    *,
    sigma_px: float = 0.5,
    point_column: str = "point",
) -> list[SpotObservation]:
    """Detections of a wand-free session as spot observations without slopes: one IRED
    position per ``frame`` (or per ``point`` name where no frame is given), pixel σ
    ``sigma_px``; a detection whose ``point`` is in ``named`` (a floor mark, an end of a known
    distance) carries that name in ``extra[point_column]``."""
    names = set(named)
    position: dict[object, int] = {}
    out = []
    for d in detections:
        key = ("frame", d.frame) if d.frame is not None else ("point", d.point)
        bracket = position.setdefault(key, len(position))
        out.append(
            SpotObservation(
                camera=d.camera, bracket=bracket, timestamp_ns=d.timestamp_ns or 0,
                current_ma=0.0, u_px=d.u_px, v_px=d.v_px, sigma_px=sigma_px,
                slope=math.nan, sigma_slope=math.nan, flags=(),
                extra={point_column: d.point} if d.point in names else {},
            )
        )  # fmt: skip
    return out
