"""The demo's room: a smaller or reseeded copy of a simulated room, and its calibration, cached.

:func:`demo_room` derives the room the demo runs from a room configuration (by default
``deploy/room.example.toml``): its first ``cameras`` cameras and first ``robots`` robots, the
cameras' noise seeds moved by ``seed`` (seed 0 keeps the file's), every node a Zenoh client
of one router at ``endpoint``, calibration files taken from ``calibration_dir``, and the
fusion node's ``realtime_priority`` set to ``realtime_priority`` (None keeps the file's).

:func:`ensure_calibration` gives that folder: the room's cameras calibrated from simulated
captures by :func:`space.calibration.room.calibrate_room_sim` (seeds of its own, never the
cameras'), written once into a cache folder named by a hash of everything the result depends on (the
cameras' sources other than their noise seeds, their image sizes, the calibration seed and
the source code of the packages that render and calibrate), so a later run with the same
cameras reuses it and a code change recalibrates.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

from space.config import RoomConfig, SimSource, ZenohSettings, dump_room, load_room
from space.errors import ConfigError

CALIBRATION_SEED = 7
SEED_STRIDE = 1000  # --seed K moves each camera's noise seed by K * SEED_STRIDE
MAX_SEED = 999  # keeps the cameras' seeds far below the calibration sessions' (>= 1_000_000)
CONNECT_TIMEOUT_S = 10.0
_CODE_PACKAGES = ("space", "space.calibration", "space.nodes")


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/space`` (``~/.cache/space`` when unset)."""
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "space"


def demo_room(
    base: RoomConfig,
    *,
    endpoint: str,
    calibration_dir: Path,
    cameras: int | None = None,
    robots: int | None = None,
    seed: int = 0,
    realtime_priority: int | None = None,
) -> RoomConfig:
    """The room the demo runs (see the module notes); ConfigError naming what is wrong."""
    n_cams = len(base.cameras) if cameras is None else cameras
    n_robots = len(base.robots) if robots is None else robots
    if not 1 <= n_cams <= len(base.cameras):
        raise ConfigError(
            f"--cameras {n_cams}: {base.path} has {len(base.cameras)} cameras (choose 1 to "
            f"{len(base.cameras)})"
        )
    if not 1 <= n_robots <= len(base.robots):
        raise ConfigError(
            f"--robots {n_robots}: {base.path} has {len(base.robots)} robots (choose 1 to "
            f"{len(base.robots)})"
        )
    if not 0 <= seed <= MAX_SEED:
        raise ConfigError(f"--seed {seed}: choose 0 to {MAX_SEED}")
    chosen = []
    for cam in base.cameras[:n_cams]:
        if not isinstance(cam.source, SimSource):
            raise ConfigError(
                f"{base.path}: camera {cam.id!r} has a {cam.source.kind!r} source; the demo "
                "runs simulated cameras only"
            )
        source = dataclasses.replace(cam.source, seed=cam.source.seed + SEED_STRIDE * seed)
        calibration = Path(calibration_dir) / f"{cam.id}.toml"
        chosen.append(dataclasses.replace(cam, source=source, calibration=calibration))
    for robot in base.robots[:n_robots]:
        if robot.trajectory is None:
            raise ConfigError(f"{base.path}: robot {robot.id!r} needs a trajectory in the demo")
    zenoh = ZenohSettings(
        mode="client",
        connect=(endpoint,),
        connect_timeout_s=base.zenoh.connect_timeout_s or CONNECT_TIMEOUT_S,
        reconnect_initial_s=base.zenoh.reconnect_initial_s,
        reconnect_max_s=base.zenoh.reconnect_max_s,
    )
    router = dataclasses.replace(base.router, listen=(endpoint,), connect=())
    return dataclasses.replace(
        base,
        zenoh=zenoh,
        router=router,
        fusion=base.fusion
        if realtime_priority is None
        else dataclasses.replace(base.fusion, realtime_priority=realtime_priority),
        cameras=tuple(chosen),
        robots=base.robots[:n_robots],
    )


def write_room(room: RoomConfig, path: Path) -> RoomConfig:
    """Write ``room`` at ``path`` and read it back (so it is checked as any room file is)."""
    return load_room(dump_room(room, path))


def _code_hash() -> str:
    digest = hashlib.sha256()
    for name in _CODE_PACKAGES:
        top = Path(importlib.import_module(name).__file__).parent
        for path in sorted(top.rglob("*.py")):
            digest.update(f"{name}/{path.relative_to(top)}".encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()


def calibration_key(room: RoomConfig, seed: int = CALIBRATION_SEED) -> str:
    """The cache name of ``room``'s calibration (see the module notes)."""
    cameras = []
    for cam in room.cameras:
        source = dataclasses.asdict(cam.source)
        source.pop("seed", None)
        cameras.append({"id": cam.id, "source": source, "resolution_px": cam.resolution_px})
    text = json.dumps({"cameras": cameras, "seed": seed, "code": _code_hash()}, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def calibration_folder(room: RoomConfig, cache_dir: Path, seed: int = CALIBRATION_SEED) -> Path:
    """Where ``room``'s calibration is cached under ``cache_dir``."""
    return Path(cache_dir) / "demo-calibration" / calibration_key(room, seed)


def is_calibrated(room: RoomConfig, folder: Path) -> bool:
    """Whether ``folder`` holds a calibration file for every camera of ``room``."""
    return all((Path(folder) / f"{cam.id}.toml").is_file() for cam in room.cameras)


def ensure_calibration(
    room: RoomConfig,
    cache_dir: Path,
    *,
    seed: int = CALIBRATION_SEED,
    progress: Callable[[str], None] = lambda _: None,
) -> Path:
    """The folder of ``room``'s calibration files (``<camera id>.toml``), calibrating from
    simulated captures into ``cache_dir`` the first time."""
    folder = calibration_folder(room, cache_dir, seed)
    if is_calibrated(room, folder):
        return folder
    shutil.rmtree(folder, ignore_errors=True)  # an incomplete one
    from space.calibration.room import calibrate_room_sim

    folder.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=".calibrating-", dir=folder.parent))
    try:
        cameras = tuple(
            dataclasses.replace(c, calibration=work / f"{c.id}.toml") for c in room.cameras
        )
        calibrate_room_sim(
            dataclasses.replace(room, cameras=cameras), None, seed=seed, progress=progress
        )
        try:
            work.rename(folder)
        except OSError:  # another run finished first; its files are as good
            if not folder.is_dir():
                raise
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return folder
