"""Shared fixtures.

``room_calibration``: the example room (``deploy/room.example.toml``) copied to a temporary
folder, with every camera's calibration file written beside it by the simulated calibration
procedures (:func:`space.calibration.room.calibrate_room_sim`): the nodes then run on calibrated,
not true, parameters. Computed once per test session.

Property tests draw their examples from a seed fixed per test (``derandomize``), so a run of
the suite and the next run of the same code try the same cases; set ``HYPOTHESIS_PROFILE=
explore`` to search afresh.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
from hypothesis import settings

from space.config import RoomConfig, load_room

settings.register_profile("fixed", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "fixed"))

EXAMPLE_ROOM = Path(__file__).resolve().parents[1] / "deploy" / "room.example.toml"


@pytest.fixture(scope="session")
def room_calibration(tmp_path_factory: pytest.TempPathFactory) -> RoomConfig:
    from space.calibration.room import calibrate_room_sim

    root = tmp_path_factory.mktemp("calibrated-room")
    config = root / "room.toml"
    shutil.copyfile(EXAMPLE_ROOM, config)
    room = load_room(config)
    calibrate_room_sim(room, None)
    return room
