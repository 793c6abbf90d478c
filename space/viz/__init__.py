"""Rerun visualisation of a room: the one package that imports rerun.

What a recording holds (entity paths; ids escaped as Rerun path parts):

- ``world``: the room frame, metres, Z up (static): ``world/room`` box edges, ``world/floor``
  1 m grid, ``world/axes`` x/y/z arrows at the origin, ``world/camera_ids`` labels at the camera
  centres saying where each pose came from;
- ``world/cameras/<id>``: each camera's pose (``Transform3D``, camera -> room) and ``Pinhole``
  (OpenCV camera frame, x right, y down, z forward); beneath it, in the camera's pixels,
  ``image`` (the image's outline, static), ``spots`` (a square round each spot the camera
  saw, red if saturated; its radiometric distance is the label shown on hover), ``robots``
  (the robots' latest fused positions projected into the image, labelled) and ``preview``;
- ``world/robots/<name>``: ``position`` (labelled point), ``trail`` (recent positions),
  ``covariance`` (3σ ellipsoid), ``rays`` (from the cameras used to the fused point); cleared
  when the robot has not been updated for a while;
- ``world/truth/<robot>``: simulated ground truth, a magenta wire sphere round the true position,
  with its own trail;
- ``plots/cameras``, ``plots/residual_px``, ``plots/latency_ms``, ``plots/error_mm``: one series
  per robot; ``logs``: camera and fusion status changes;
- ``raw/<key>``: every JSON message as received (``key``, ``payload``, ``received_ns``), so a
  recording can be replayed (:func:`read_raw`); ``config``: the room configuration and the
  cameras' calibration files as text (static, :func:`read_config`).

Timelines: ``capture_time`` (the message's ``timestamp_ns``; a timestamp on an epoch clock, a
duration on a simulated clock that starts near zero) and ``sequence`` (order of arrival at the
recorder).

Its modules, one concept each: :mod:`~space.viz.names` (entity paths, timelines, the
error), :mod:`~space.viz.scene` (what is static in a room: cameras and robots),
:mod:`~space.viz.blueprint` (the viewer's default layout), :mod:`~space.viz.logger` (drawing a
room's messages, with :mod:`~space.viz.drawing`'s shapes and :mod:`~space.viz.columns`'
batches), :mod:`~space.viz.recording` (a recording stream and its sinks),
:mod:`~space.viz.writer` (the .rrd file, valid whenever its writer dies),
:mod:`~space.viz.program` (the Rerun command-line program) and :mod:`~space.viz.reader`
(reading a recording back).
"""

from space.viz.blueprint import blueprint
from space.viz.logger import RoomLogger
from space.viz.names import (
    APPLICATION_ID,
    CAPTURE_TIMELINE,
    CONFIG_ROOM_FILE,
    CONFIG_ROOT,
    RAW_ROOT,
    SEQUENCE_TIMELINE,
    VizError,
    raw_entity,
)
from space.viz.program import rerun_cli
from space.viz.reader import RawMessage, iter_raw, read_config, read_points3d, read_raw
from space.viz.recording import Recording, Sinks
from space.viz.scene import (
    POSE_FROM_CALIBRATION,
    POSE_FROM_SIM,
    Scene,
    SceneCamera,
    scene_from_room,
)
from space.viz.writer import RrdAppender, finalise_rrd, stream_messages

__all__ = [
    "APPLICATION_ID",
    "CAPTURE_TIMELINE",
    "CONFIG_ROOM_FILE",
    "CONFIG_ROOT",
    "POSE_FROM_CALIBRATION",
    "POSE_FROM_SIM",
    "RAW_ROOT",
    "SEQUENCE_TIMELINE",
    "RawMessage",
    "Recording",
    "RoomLogger",
    "RrdAppender",
    "Scene",
    "SceneCamera",
    "Sinks",
    "VizError",
    "blueprint",
    "finalise_rrd",
    "iter_raw",
    "raw_entity",
    "read_config",
    "read_points3d",
    "read_raw",
    "rerun_cli",
    "scene_from_room",
    "stream_messages",
]
