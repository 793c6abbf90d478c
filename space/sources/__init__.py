"""Frame sources behind one small interface (:mod:`space.sources.base`).

``sim`` renders the room with the simulator, ``folder`` replays a frame folder, ``opencv``
drives a V4L2 camera, ``pylon`` a Basler camera (pypylon, optional). :func:`make_source` builds
the one a camera's configuration names; the pylon module is only imported when used.
"""

from __future__ import annotations

import threading

from space.config import FolderSource, OpenCVSource, PylonSource, RoomConfig, SimSource
from space.sources.base import Capture, FrameSource, SourceError, SourceExhausted
from space.sources.clock import Clock, SimulatedClock, WallClock

__all__ = [
    "Capture",
    "Clock",
    "FrameSource",
    "SimulatedClock",
    "SourceError",
    "SourceExhausted",
    "WallClock",
    "make_source",
]


def make_source(
    room: RoomConfig,
    camera_id: str,
    *,
    clock: Clock | None = None,
    stop: threading.Event | None = None,
) -> FrameSource:
    """The (unopened) frame source of camera ``camera_id`` in ``room``. ``clock`` paces and
    stamps simulated sources (wall time by default); other sources stamp their own frames.
    ``stop``: the node's stop event, which ends a simulated source's wait on the clock for a
    frame at once (a shared clock would otherwise let a stopping node wait out its grace);
    other sources do not wait on the clock."""
    camera = room.camera(camera_id)
    source = camera.source
    resolution = tuple(camera.resolution_px)
    if isinstance(source, SimSource):
        from space.sources.sim import SimFrameSource

        return SimFrameSource(room, camera_id, clock=clock, stop=stop)
    if isinstance(source, FolderSource):
        from space.sources.folder import FolderFrameSource

        return FolderFrameSource(source.path, camera_id, loop=source.loop, resolution_px=resolution)
    if isinstance(source, OpenCVSource):
        from space.sources.opencv import OpenCVFrameSource

        return OpenCVFrameSource(source.device, resolution_px=resolution)
    if isinstance(source, PylonSource):
        from space.sources.pylon import PylonFrameSource

        return PylonFrameSource(source.serial, emulation=source.emulation, resolution_px=resolution)
    raise SourceError(f"camera {camera_id!r}: unknown source {source!r}")
