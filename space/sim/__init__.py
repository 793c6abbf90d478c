"""Physically based IRED–camera simulator: the test bench for everything downstream.

``SimCamera`` (the main renderer) and ``space.sim.alt.AltSimCamera`` (an independent second
renderer) share only the API types of :mod:`space.sim.scene`. Frame-folder sessions are in
:mod:`space.sim.sessions`.
"""

from space.sim.camera import SimCamera
from space.sim.profiles import PROFILES, SimProfile, get_profile
from space.sim.scene import Emitter, EmitterTruth, SimFrame

__all__ = [
    "PROFILES",
    "Emitter",
    "EmitterTruth",
    "SimCamera",
    "SimFrame",
    "SimProfile",
    "get_profile",
]
