"""The simulated frame source: the simulator renders one camera's view of the configured room.

The camera sits at its TRUE pose in the simulated world (the room config's sim source:
``position_m`` looking at ``look_at_m``); a node using this source still only knows what its
calibration file says. Robots move on their configured trajectories, each IRED on or off by
its identity code at the frame's time (``RobotConfig.ired_on`` with the room's identity
cycle) or, with current-level codes, driven at the level of the code's bit then
(``RobotConfig.current_at_ma``; the renderer's emitter turns that current into light with its
threshold, droop and thermal drift), and pointing along its configured axis.

Time: each frame starts at the clock's present, is stamped at mid-exposure, and the source
then waits on the clock for the frame's duration (exposure plus readout); a ``stop`` event
set meanwhile ends that wait at once and the capture fails (the bracket is dropped rather than
delivered with frames at wrong times). On a
:class:`~space.sources.clock.WallClock` that paces the simulation to real time (when rendering
cannot keep up, frames simply come later); on a
:class:`~space.sources.clock.SimulatedClock` it runs in simulated time, as fast as the machine
renders. Frames use the simulator's fast path (windows around the spots with the full noise
model, a statistically equivalent background elsewhere) unless ``full_frame``.

Each :class:`~space.sources.base.Capture` carries a :class:`SimTruth` (robot positions and
their spots at the capture time) for tests, benches and viewers.
"""

from __future__ import annotations

import threading
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from space.config import RoomConfig, SimSource
from space.errors import ConfigError
from space.geometry import Pose
from space.sim.scene import Emitter
from space.sim.sessions import make_camera
from space.sources.base import Capture, FrameSource, SourceError, check_exposure
from space.sources.clock import Clock, WallClock


@dataclass(frozen=True, eq=False)
class SimTruth:
    """Ground truth of one simulated frame, one entry per robot of the room, in config order.

    ``robot_ids`` (N,); ``position_m`` (N, 3) IRED positions in the room at the capture time;
    ``on`` (N,) IRED lit; ``pixel_px`` (N, 2) true distorted spot centres (NaN outside the
    lens's field); ``in_image`` (N,); ``distance_m`` (N,) IRED to the camera centre;
    ``theta_c_rad``, ``theta_e_rad`` (N,) off-axis angles at the camera and at the emitter.
    """

    robot_ids: tuple[str, ...]
    position_m: np.ndarray
    on: np.ndarray
    pixel_px: np.ndarray
    in_image: np.ndarray
    distance_m: np.ndarray
    theta_c_rad: np.ndarray
    theta_e_rad: np.ndarray


class SimFrameSource(FrameSource):
    """Camera ``camera_id`` of ``room`` (its source must be ``kind = "sim"``), rendered.

    ``clock``: wall time by default (see the module notes). ``stop``: the node's stop event,
    which ends a wait for a frame. ``ambient_scale`` scales the room's ambient IR.
    ``full_frame``: render every pixel through the full noise model (tens of ms per frame)
    instead of the fast path.
    """

    def __init__(
        self,
        room: RoomConfig,
        camera_id: str,
        *,
        clock: Clock | None = None,
        stop: threading.Event | None = None,
        ambient_scale: float = 1.0,
        full_frame: bool = False,
    ) -> None:
        camera = room.camera(camera_id)
        if not isinstance(camera.source, SimSource):
            raise SourceError(
                f"camera {camera_id!r}: source kind is {camera.source.kind!r}, not 'sim'"
            )
        self.room = room
        self.camera = camera
        self.clock = clock or WallClock()
        self.stop = stop
        self.ambient_scale = float(ambient_scale)
        self.full_frame = full_frame
        self._cycle_ns = room.fusion.identity_cycle_ns
        for robot in room.robots:
            if robot.trajectory is None:
                raise SourceError(
                    f"sim camera {camera_id!r}: robot {robot.id!r} has no trajectory to move on"
                )
        self._drift_seeds = [zlib.crc32(r.id.encode()) for r in room.robots]
        self.pose = Pose.look_at(
            np.asarray(camera.source.position_m), np.asarray(camera.source.look_at_m)
        )
        self._sim = None
        self._open = False

    def describe(self) -> str:
        s = self.camera.source
        return f"sim camera {self.camera.id} (profile {s.profile}, seed {s.seed}, {s.renderer})"

    def open(self) -> None:
        if self._sim is not None:
            self._open = True
            return
        s = self.camera.source
        try:
            sim = make_camera(
                s.renderer, s.profile, s.seed, self.pose.R_world_from_cam,
                self.pose.t_world_from_cam, self.camera.id,
            )  # fmt: skip
        except ConfigError as exc:
            raise SourceError(f"{self.describe()}: {exc}") from None
        size = (sim.true_intrinsics.width, sim.true_intrinsics.height)
        if size != tuple(self.camera.resolution_px):
            w, h = self.camera.resolution_px
            raise SourceError(
                f"{self.describe()}: the profile's sensor is {size[0]}x{size[1]} px, the camera "
                f"is configured as {w}x{h}"
            )
        self._sim = sim
        self._open = True

    def prepare(self, exposures_s: Sequence[float]) -> None:
        if self._sim is None or not self._open:
            raise SourceError(f"{self.describe()}: prepare before open")
        if not self.full_frame:
            self._sim.prepare(exposures_s, ambient_scale=self.ambient_scale)

    def close(self) -> None:
        # The simulated camera is kept: opened again, it is the same unit, its noise goes on.
        self._open = False

    def emitters(self, timestamp_ns: int) -> list[Emitter]:
        """The robots' IREDs at ``timestamp_ns`` on the room's clock."""
        time_s = timestamp_ns * 1e-9
        cycle = self._cycle_ns
        return [
            Emitter(
                position_m=robot.position_m(time_s),
                axis=robot.ired_axis,
                current_ma=robot.current_at_ma(timestamp_ns, cycle)
                if robot.identity_levels_ma
                else robot.current_ma,
                on=robot.ired_on(timestamp_ns, cycle),
                drift_seed=seed,
            )
            for robot, seed in zip(self.room.robots, self._drift_seeds, strict=True)
        ]

    def capture(self, exposure_s: float) -> Capture:
        sim = self._sim
        if sim is None or not self._open:
            raise SourceError(f"{self.describe()}: capture before open")
        exposure = check_exposure(exposure_s, self.describe())
        start_ns = self.clock.now_ns()
        applied = sim.applied_exposure_s(exposure)
        mid_ns = start_ns + round(applied * 5e8)
        emitters = self.emitters(mid_ns)
        try:
            frame = sim.capture(
                emitters,
                exposure,
                mid_ns,
                full_frame=self.full_frame,
                ambient_scale=self.ambient_scale,
            )
        except ConfigError as exc:
            raise SourceError(f"{self.describe()}: {exc}") from None
        if not self.clock.sleep_until(
            start_ns + round(sim.frame_time_s(exposure) * 1e9), self.stop
        ):
            raise SourceError(f"{self.describe()}: stopped while a frame was exposed")
        truth = SimTruth(
            robot_ids=self.room.robot_ids,
            position_m=np.array([e.position_m for e in emitters]).reshape(-1, 3),
            on=np.array([e.on for e in emitters], dtype=bool),
            pixel_px=np.array([t.pixel_px for t in frame.truth]).reshape(-1, 2),
            in_image=np.array([t.in_image for t in frame.truth], dtype=bool),
            distance_m=np.array([t.distance_m for t in frame.truth]),
            theta_c_rad=np.array([t.theta_c_rad for t in frame.truth]),
            theta_e_rad=np.array([t.theta_e_rad for t in frame.truth]),
        )
        return Capture(frame.image, mid_ns, frame.exposure_s, truth)
