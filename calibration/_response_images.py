"""An exposure stack from a camera's own files: the images a glob names, times from EXIF.

Cameras write each photograph's exposure time into its EXIF (``ExposureTime``, or the APEX
``ShutterSpeedValue`` from which it follows as ``2**-value`` seconds). When the files' folder
has a ``frames.csv``, its ``exposure_s`` column is used instead, matched by file name. 8-bit
JPEG and 8- or 16-bit TIFF and PNG are read at their own depth (OpenCV), colour converted to
grey; the EXIF is read with Pillow.
"""

from __future__ import annotations

import glob
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from space.errors import CalibrationError, SpaceError
from space.frames import CSV_NAME, load_grey, read_frame_folder

EXIF_IFD = 0x8769
EXPOSURE_TIME = 33434
SHUTTER_SPEED_VALUE = 37377


@dataclass(frozen=True, eq=False)
class ImageStack:
    """``images``: (J,) grey arrays; ``exposures_s``: (J,) seconds; ``names``: (J,) paths
    as given; ``source``: where the times came from ("EXIF" or the frames.csv path)."""

    images: list[np.ndarray]
    exposures_s: list[float]
    names: list[str]
    source: str


def _positive(value: object) -> float | None:
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return number if np.isfinite(number) and number > 0 else None


def exif_exposure_s(path: Path) -> float | None:
    """The exposure time in seconds that ``path``'s EXIF records, or None."""
    try:
        with Image.open(path) as image:
            exif = image.getexif()
    except (OSError, UnidentifiedImageError):
        return None
    tags = dict(exif.get_ifd(EXIF_IFD))
    tags.update({k: v for k, v in exif.items() if k in (EXPOSURE_TIME, SHUTTER_SPEED_VALUE)})
    exposure = _positive(tags.get(EXPOSURE_TIME))
    if exposure is None and tags.get(SHUTTER_SPEED_VALUE) is not None:
        apex = _positive(2.0 ** -float(tags[SHUTTER_SPEED_VALUE]))
        exposure = apex
    return exposure


def _from_frames_csv(folder: Path, paths: list[Path]) -> dict[str, float]:
    records = {r.file: r.exposure_s for r in read_frame_folder(folder).records}
    times = {}
    for path in paths:
        if path.name not in records:
            raise CalibrationError(f"{path}: not listed in {folder / CSV_NAME}")
        times[str(path)] = records[path.name]
    return times


def read_image_stack(pattern: str) -> ImageStack:
    """The files matching ``pattern`` (a glob), sorted by name, with their exposure times.

    Raises :class:`CalibrationError` naming the pattern when it matches nothing, and the
    first file that cannot be read or whose exposure time is not recorded.
    """
    paths = [Path(p) for p in sorted(glob.glob(pattern)) if Path(p).is_file()]
    paths = [p for p in paths if p.name != CSV_NAME]
    if not paths:
        raise CalibrationError(f"{pattern}: no image files match")
    folders = {p.parent for p in paths}
    folder = next(iter(folders))
    csv_times = (
        _from_frames_csv(folder, paths)
        if len(folders) == 1 and (folder / CSV_NAME).is_file()
        else None
    )
    images, exposures = [], []
    for path in paths:
        try:
            images.append(load_grey(path))
        except SpaceError as exc:
            raise CalibrationError(str(exc)) from None
        exposure = csv_times[str(path)] if csv_times is not None else exif_exposure_s(path)
        if exposure is None:
            raise CalibrationError(
                f"{path}: no exposure time in its EXIF (ExposureTime); give the stack's "
                f"times in a {CSV_NAME}"
            )
        exposures.append(float(exposure))
    source = str(folder / CSV_NAME) if csv_times is not None else "EXIF"
    return ImageStack(images, exposures, [str(p) for p in paths], source)
