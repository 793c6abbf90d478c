"""Shared fixtures.

``room_calibration``: the example room (``deploy/room.example.toml``) copied to a temporary
folder, with every camera's calibration file written beside it by the simulated calibration
procedures (:func:`space.calibration.room.calibrate_room_sim`): the nodes then run on calibrated,
not true, parameters. Computed once per test session.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from space.config import RoomConfig, load_room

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
