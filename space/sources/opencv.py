"""The OpenCV frame source: a V4L2 camera through ``cv2.VideoCapture`` with manual exposure.

On open the camera is switched to manual exposure (``CAP_PROP_AUTO_EXPOSURE``; V4L2 calls
manual 1, some OpenCV builds 0.25) at the configured resolution, preferring a grey pixel
format (``GREY``, else colour frames are converted with BT.601 weights). V4L2 sets
``CAP_PROP_EXPOSURE`` in units of 100 µs; the exposure reported with each frame is the one the
driver reads back, not the command. After an exposure change the frames still queued in the
driver were taken at the old exposure, so ``settle_frames`` are dropped first.

Timestamps: V4L2 stamps each buffer on the monotonic clock (``CAP_PROP_POS_MSEC``), usually
at the end of the frame; the capture is stamped at that instant minus half the exposure, moved
to the wall clock. Without a buffer timestamp, the time the frame arrived is used instead.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from space.sources.base import Capture, FrameSource, SourceError, check_exposure, check_image

V4L2_EXPOSURE_UNIT_S = 100e-6
MANUAL_EXPOSURE_VALUES = (1.0, 0.25)  # V4L2's V4L2_EXPOSURE_MANUAL; older OpenCV's mapping


def exposure_to_v4l2(exposure_s: float) -> float:
    """Seconds -> V4L2 ``exposure_absolute`` units (100 µs), at least 1."""
    return max(round(exposure_s / V4L2_EXPOSURE_UNIT_S), 1)


def v4l2_to_exposure(value: float) -> float:
    """V4L2 ``exposure_absolute`` units (100 µs) -> seconds."""
    return float(value) * V4L2_EXPOSURE_UNIT_S


def to_grey(frame: np.ndarray) -> np.ndarray:
    """A frame as OpenCV returns it ((H, W), (H, W, 1), (H, W, 3) BGR or (H, W, 4) BGRA) ->
    (H, W) grey of the same dtype."""
    if frame.ndim == 3 and frame.shape[2] == 1:
        return frame[:, :, 0]
    if frame.ndim == 3 and frame.shape[2] in (3, 4):
        code = cv2.COLOR_BGRA2GRAY if frame.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        return cv2.cvtColor(frame, code)
    return frame


class _QuietOpenCV:
    """Keeps OpenCV's own warnings (printed to stderr) out while a device is probed."""

    def __enter__(self) -> None:
        self.level = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)

    def __exit__(self, *exc: object) -> None:
        cv2.utils.logging.setLogLevel(self.level)


class OpenCVFrameSource(FrameSource):
    """V4L2 device ``device`` (index, or a path such as ``/dev/video2``) at ``resolution_px``
    (W, H). ``backend``: the OpenCV capture API (V4L2 by default). ``timeout_s``: a frame
    that does not come within this time is a failed capture."""

    def __init__(
        self,
        device: int | str = 0,
        *,
        resolution_px: tuple[int, int] | None = None,
        backend: int = cv2.CAP_V4L2,
        settle_frames: int = 2,
        timeout_s: float = 2.0,
    ) -> None:
        self.device = device
        self.resolution_px = resolution_px
        self.backend = backend
        self.settle_frames = settle_frames
        self.timeout_s = timeout_s
        self._cap: cv2.VideoCapture | None = None
        self._exposure_s: float | None = None

    def describe(self) -> str:
        name = f"/dev/video{self.device}" if isinstance(self.device, int) else str(self.device)
        return f"opencv camera {name}"

    def open(self) -> None:
        if self._cap is not None:
            return
        with _QuietOpenCV():
            cap = cv2.VideoCapture(self.device, self.backend)
            if not cap.isOpened():
                cap.release()
                raise SourceError(f"{self.describe()}: cannot be opened (no such device, or busy)")
        try:
            cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
            cap.set(cv2.CAP_PROP_READ_TIMEOUT_MSEC, self.timeout_s * 1e3)
            cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter.fourcc(*"GREY"))
            if self.resolution_px is not None:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.resolution_px[0])
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.resolution_px[1])
            if not any(cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, v) for v in MANUAL_EXPOSURE_VALUES):
                raise SourceError(f"{self.describe()}: does not accept manual exposure")
        except SourceError:
            cap.release()
            raise
        self._cap = cap
        self._exposure_s = None

    def close(self) -> None:
        cap, self._cap = self._cap, None
        if cap is not None:
            cap.release()

    def _set_exposure(self, cap: cv2.VideoCapture, exposure_s: float) -> float:
        if self._exposure_s is not None and abs(self._exposure_s - exposure_s) < 1e-9:
            return self._applied_s
        if not cap.set(cv2.CAP_PROP_EXPOSURE, exposure_to_v4l2(exposure_s)):
            raise SourceError(f"{self.describe()}: cannot set exposure {exposure_s * 1e3:g} ms")
        read_back = cap.get(cv2.CAP_PROP_EXPOSURE)
        applied = v4l2_to_exposure(read_back) if read_back > 0 else None
        if applied is None:
            raise SourceError(f"{self.describe()}: does not report the exposure it applied")
        for _ in range(self.settle_frames):
            cap.grab()
        self._exposure_s = exposure_s
        self._applied_s = applied
        return applied

    def capture(self, exposure_s: float) -> Capture:
        cap = self._cap
        if cap is None:
            raise SourceError(f"{self.describe()}: capture before open")
        applied = self._set_exposure(cap, check_exposure(exposure_s, self.describe()))
        ok, frame = cap.read()
        arrived_ns = time.time_ns()
        if not ok or frame is None:
            raise SourceError(f"{self.describe()}: no frame (device gone or stalled)")
        image = check_image(to_grey(frame), self.resolution_px, self.describe())
        buffer_ms = cap.get(cv2.CAP_PROP_POS_MSEC)
        if buffer_ms > 0:
            end_ns = arrived_ns - time.monotonic_ns() + round(buffer_ms * 1e6)
        else:
            end_ns = arrived_ns
        return Capture(np.ascontiguousarray(image), end_ns - round(applied * 5e8), applied)
