"""The pylon frame source: a Basler camera through pypylon (optional: ``pip install space[pylon]``).

The camera is put in software-trigger mode (``TriggerSelector = FrameStart``, ``TriggerMode =
On``, ``TriggerSource = Software``) with automatic exposure and gain off, so each
``capture(exposure_s)`` sets ``ExposureTime`` (µs; ``ExposureTimeAbs`` on older GigE models),
triggers one frame and retrieves it; the exposure reported is the value the camera reads back
after rounding it to its own step. Frames are stamped on the host's wall clock: the trigger
instant plus half the exposure (the camera's tick counter is not on the room's clock).

``emulation``: pylon's camera emulation (``PYLON_CAMEMU``, set here before pypylon is first
imported), so the SDK path runs without hardware; ``image_folder`` makes the emulated camera
deliver the images of that folder in file-name order (``TestImageSelector = Off``,
``ImageFileMode = On``, ``ImageFilename``) instead of its test patterns.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from space.sources.base import Capture, FrameSource, SourceError, check_exposure, check_image

EMULATION_CLASS = "BaslerCamEmu"


def _import_pylon(emulation: bool) -> Any:
    """pypylon's ``pylon`` module; with ``emulation`` the emulated camera is enabled first."""
    if emulation and "pypylon" not in sys.modules:
        os.environ.setdefault("PYLON_CAMEMU", "1")
    try:
        from pypylon import pylon
    except ImportError as exc:
        raise SourceError(
            f"pylon camera: pypylon cannot be imported ({exc}); install space[pylon]"
        ) from None
    return pylon


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


class PylonFrameSource(FrameSource):
    """The Basler camera with ``serial`` (None: the first found), at ``resolution_px`` (W, H)
    and ``pixel_format`` (``Mono8``; ``Mono12``/``Mono16`` give uint16 frames)."""

    def __init__(
        self,
        serial: str | None = None,
        *,
        emulation: bool = False,
        resolution_px: tuple[int, int] | None = None,
        pixel_format: str = "Mono8",
        image_folder: str | Path | None = None,
        timeout_s: float = 2.0,
    ) -> None:
        self.serial = serial
        self.emulation = emulation
        self.resolution_px = resolution_px
        self.pixel_format = pixel_format
        self.image_folder = None if image_folder is None else Path(image_folder)
        self.timeout_s = timeout_s
        self._pylon: Any = None
        self._camera: Any = None
        self._exposure_node: Any = None

    def describe(self) -> str:
        kind = "emulated pylon camera" if self.emulation else "pylon camera"
        return f"{kind} {self.serial or '(first found)'}"

    # --- open / close ------------------------------------------------------------------------

    def _device(self, pylon: Any) -> Any:
        factory = pylon.TlFactory.GetInstance()
        devices = list(factory.EnumerateDevices())
        emulated = [d for d in devices if d.GetDeviceClass() == EMULATION_CLASS]
        candidates = emulated if self.emulation else [d for d in devices if d not in emulated]
        if self.serial is not None:
            candidates = [d for d in candidates if d.GetSerialNumber() == self.serial]
        if not candidates:
            found = ", ".join(f"{d.GetSerialNumber()} ({d.GetDeviceClass()})" for d in devices)
            hint = ""
            if self.emulation and not emulated:
                hint = "; PYLON_CAMEMU must be set before pypylon is first imported"
            raise SourceError(f"{self.describe()}: not found (found: {found or 'none'}){hint}")
        return factory.CreateDevice(candidates[0])

    def _configure(self, camera: Any) -> None:
        if self.resolution_px is not None:
            width, height = self.resolution_px
            if width > camera.Width.Max or height > camera.Height.Max:
                raise SourceError(
                    f"{self.describe()}: {width}x{height} px is larger than the sensor "
                    f"({camera.Width.Max}x{camera.Height.Max})"
                )
            camera.Width.Value = width
            camera.Height.Value = height
        camera.PixelFormat.Value = self.pixel_format
        for name in ("ExposureAuto", "GainAuto"):
            node = getattr(camera, name, None)
            if node is not None and node.IsWritable():
                node.Value = "Off"
        camera.TriggerSelector.Value = "FrameStart"
        camera.TriggerMode.Value = "On"
        camera.TriggerSource.Value = "Software"
        if self.emulation and self.image_folder is not None:
            camera.TestImageSelector.Value = "Off"
            camera.ImageFileMode.Value = "On"
            camera.ImageFilename.Value = str(self.image_folder)
        for name in ("ExposureTime", "ExposureTimeAbs"):
            node = getattr(camera, name, None)
            if node is not None and node.IsWritable():
                self._exposure_node = node
                break
        else:
            raise SourceError(f"{self.describe()}: has no writable exposure time")

    def open(self) -> None:
        if self._camera is not None:
            return
        pylon = _import_pylon(self.emulation)
        camera = None
        try:
            camera = pylon.InstantCamera(self._device(pylon))
            camera.Open()
            self._configure(camera)
            camera.StartGrabbing(pylon.GrabStrategy_OneByOne)
        except SourceError:
            self._release(camera)
            raise
        except Exception as exc:
            self._release(camera)
            raise SourceError(f"{self.describe()}: cannot be opened: {_one_line(exc)}") from None
        self._pylon, self._camera = pylon, camera

    @staticmethod
    def _release(camera: Any) -> None:
        if camera is None:
            return
        try:
            if camera.IsGrabbing():
                camera.StopGrabbing()
            if camera.IsOpen():
                camera.Close()
        except Exception:  # the camera may already be gone; closing must not raise
            pass

    def close(self) -> None:
        camera, self._camera = self._camera, None
        self._release(camera)
        self._exposure_node = None

    # --- capture -----------------------------------------------------------------------------

    def capture(self, exposure_s: float) -> Capture:
        camera, pylon = self._camera, self._pylon
        if camera is None:
            raise SourceError(f"{self.describe()}: capture before open")
        exposure = check_exposure(exposure_s, self.describe())
        timeout_ms = round((self.timeout_s + exposure) * 1e3)
        try:
            node = self._exposure_node
            node.Value = min(max(exposure * 1e6, node.Min), node.Max)
            applied = float(node.Value) * 1e-6
            camera.WaitForFrameTriggerReady(timeout_ms, pylon.TimeoutHandling_ThrowException)
            trigger_ns = time.time_ns()
            camera.ExecuteSoftwareTrigger()
            result = camera.RetrieveResult(timeout_ms, pylon.TimeoutHandling_Return)
        except Exception as exc:
            raise SourceError(f"{self.describe()}: capture failed: {_one_line(exc)}") from None
        if result is None or not result.IsValid():
            raise SourceError(f"{self.describe()}: no frame within {timeout_ms} ms")
        try:
            if not result.GrabSucceeded():
                raise SourceError(
                    f"{self.describe()}: grab failed: {result.ErrorDescription} "
                    f"(error {result.ErrorCode:#x})"
                )
            image = np.array(result.Array, copy=True)
        finally:
            result.Release()
        check_image(image, self.resolution_px, self.describe())
        return Capture(image, trigger_ns + round(applied * 5e8), applied)
