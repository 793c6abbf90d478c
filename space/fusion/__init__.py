"""Fusion core: camera observations of IREDs -> identified 3D robot positions.

``solver``: one IRED's position from several cameras' pixels and radiometric ranges;
``tracker``: constant-velocity tracks updated asynchronously by each camera;
``identity``: binding tracks to robots from their IRED on/off codes;
``engine``: tracker and identity together, as the fusion node uses them.
"""

from space.fusion.dlt import triangulate_dlt
from space.fusion.engine import Fusion, RobotEstimate
from space.fusion.errors import FusionError
from space.fusion.identity import IdentityConfig, IdentityDecoder
from space.fusion.solver import PointObservation, PointSolution, solve_point
from space.fusion.tracker import Association, Spot, Tracker, TrackerConfig, TrackEstimate

__all__ = [
    "Association",
    "Fusion",
    "FusionError",
    "IdentityConfig",
    "IdentityDecoder",
    "PointObservation",
    "PointSolution",
    "RobotEstimate",
    "Spot",
    "TrackEstimate",
    "Tracker",
    "TrackerConfig",
    "solve_point",
    "triangulate_dlt",
]
