"""The frame-source interface every camera node captures through.

A source is a context manager (``open``/``close``) whose ``capture(exposure_s)`` returns one
:class:`Capture`: the grey image, its mid-exposure timestamp and the exposure the camera
actually applied (cameras round and offset the command). ``capture_bracket`` takes one frame
per exposure of a bracket; sources that replay recordings override it to keep a recorded
bracket together. Every failure is a :class:`SourceError` whose one line names the source and
what failed; :class:`SourceExhausted` means a replay has no more frames (not a fault).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Self

import numpy as np

from space.errors import SpaceError


class SourceError(SpaceError):
    """A frame source cannot open, capture or deliver a usable frame."""


class SourceExhausted(SourceError):
    """A replayed source has delivered its last frame."""


@dataclass(frozen=True, eq=False)
class Capture:
    """One frame from a source.

    ``image``: (H, W) uint8 or uint16 grey levels as the camera gives them. ``timestamp_ns``:
    capture time at mid-exposure, ns on the room's clock. ``exposure_s``: the exposure actually
    applied (s). ``truth``: ground truth of simulated sources (tests, benches, viewers only;
    the estimator never reads it), None otherwise.
    """

    image: np.ndarray
    timestamp_ns: int
    exposure_s: float
    truth: Any = None


class FrameSource(ABC):
    """A camera, a simulator or a recording that delivers grey frames on request.

    ``controls_exposure``: whether ``capture`` applies the exposure asked for (a recording
    replays the exposures it holds, so a node must not adapt its bracket to it).
    """

    controls_exposure: bool = True

    @abstractmethod
    def open(self) -> None:
        """Acquire the device or data; SourceError if it cannot be had."""

    @abstractmethod
    def close(self) -> None:
        """Release it; idempotent."""

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def prepare(self, exposures_s: Sequence[float]) -> None:
        """Get ready to deliver frames at these exposures (s) at the camera's rate, once open
        (a simulated camera renders its background tiles); a camera needs nothing by default."""
        return None

    @abstractmethod
    def describe(self) -> str:
        """One line saying what the source is (for status messages and errors)."""

    @abstractmethod
    def capture(self, exposure_s: float) -> Capture:
        """One frame at ``exposure_s`` (s)."""

    def capture_bracket(self, exposures_s: Sequence[float]) -> list[Capture]:
        """One frame per exposure of a bracket, in the order given."""
        return [self.capture(t) for t in exposures_s]


def check_image(image: Any, resolution_px: tuple[int, int] | None, what: str) -> np.ndarray:
    """``image`` as a grey (H, W) uint8/uint16 array of ``resolution_px`` = (W, H) when given;
    SourceError naming ``what`` (the source and frame) otherwise."""
    if not isinstance(image, np.ndarray):
        raise SourceError(f"{what}: frame is a {type(image).__name__}, not an image array")
    if image.ndim != 2:
        raise SourceError(f"{what}: frame has shape {image.shape}, expected a grey (H, W) image")
    if image.dtype not in (np.uint8, np.uint16):
        raise SourceError(f"{what}: frame dtype is {image.dtype}, expected uint8 or uint16")
    if resolution_px is not None and (image.shape[1], image.shape[0]) != tuple(resolution_px):
        w, h = resolution_px
        raise SourceError(
            f"{what}: frame is {image.shape[1]}x{image.shape[0]} px, the camera is configured "
            f"as {w}x{h}"
        )
    return image


def check_exposure(exposure_s: float, what: str) -> float:
    """``exposure_s`` as a positive finite float; SourceError naming ``what`` otherwise."""
    try:
        value = float(exposure_s)
    except (TypeError, ValueError):
        raise SourceError(f"{what}: exposure {exposure_s!r} is not a number") from None
    if not (np.isfinite(value) and value > 0):
        raise SourceError(f"{what}: exposure must be a positive time in s, got {exposure_s!r}")
    return value
