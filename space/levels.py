"""Current-level identity codes: which drive currents a room's IREDs use, and whether its
calibration can tell them apart.

With ``identity_levels_ma = (high, low)`` a robot's IRED is never dark: a 1 bit of its code
drives it at ``high`` mA, a 0 bit at ``low`` mA. A camera cannot know which, so it evaluates
eq. 5 at each level; the radiometric ranges of the two differ by the factor

    q = sqrt((k1·high + k3) / (k1·low + k3))

(the background term ``k5 Pe + k6`` is left out here: it is a small part of the slope). The
fusion tells the levels apart by comparing those ranges with the geometry's (two or more
cameras) or a spot's brightness between code slots (one camera), so ``ln q`` must stand well
clear of a range's relative noise at the room's farthest distance: at least
:data:`SEPARATION_SIGMAS` times it. That noise is taken from the calibration: half its relative
scatter of ΔE_r about the model (``rel_model_sigma``), grown with the square of the distance
beyond the farthest calibrated one (the signal falls as 1/d²). Each level must also lie within
the calibration's current range (``[radiometric] currents_ma``), where k1 and k3 hold.

Pure: numbers in, numbers and one-line ConfigErrors out.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np

from space.calibfile import CameraCalibration
from space.config import RobotConfig, RoomConfig
from space.errors import ConfigError

SEPARATION_SIGMAS = 10.0
CURRENT_TOLERANCE_MA = 1e-6


def room_levels_ma(robots: Sequence[RobotConfig]) -> tuple[float, float] | None:
    """The room's (high, low) levels in mA, or None for on/off codes (the config holds every
    robot to one scheme)."""
    return robots[0].identity_levels_ma if robots else None


def range_ratio(k1: float, k3: float, high_ma: float, low_ma: float) -> float:
    """q: the factor between a spot's ranges evaluated at ``high_ma`` and at ``low_ma``
    (NaN where eq. 5's numerator is not positive at a level)."""
    num_high, num_low = k1 * high_ma + k3, k1 * low_ma + k3
    if not (num_high > 0 and num_low > 0):
        return math.nan
    return math.sqrt(num_high / num_low)


def relative_range_sigma(calibration: CameraCalibration, distance_m: float) -> float:
    """A range's relative σ at ``distance_m`` by the calibration (see the module notes)."""
    model = calibration.radiometric
    assert model is not None
    distances = calibration.radiometric_info.get("distances_m") or [distance_m]
    farthest = max(float(d) for d in distances)
    growth = max(1.0, (distance_m / farthest) ** 2)
    return 0.5 * max(model.rel_model_sigma, 1e-4) * growth


def smallest_ratio(calibration: CameraCalibration, high_ma: float, distance_m: float) -> float:
    """The smallest ``high / low`` current ratio this camera tells apart at ``distance_m``:
    the ``low`` whose range factor q reaches ``exp(SEPARATION_SIGMAS · σ_rel)``."""
    model = calibration.radiometric
    assert model is not None
    k1, k3 = float(model.k[0]), float(model.k[1])
    q2 = math.exp(2.0 * SEPARATION_SIGMAS * relative_range_sigma(calibration, distance_m))
    low = ((k1 * high_ma + k3) / q2 - k3) / k1
    return high_ma / low if low > 0 else math.inf


def farthest_m(room: RoomConfig, centre_m: np.ndarray) -> float:
    """The largest distance (m) from ``centre_m`` to a corner of the room's box."""
    corners = np.array(
        [[x, y, z] for x in (0, room.size_m[0]) for y in (0, room.size_m[1]) for z in (0, 1)]
    )
    corners[:, 2] *= room.size_m[2]
    return float(np.max(np.linalg.norm(corners - np.asarray(centre_m), axis=1)))


def check_levels(
    room: RoomConfig, calibrations: Iterable[tuple[str, str, CameraCalibration]]
) -> None:
    """Raise ConfigError when the room's level codes cannot be read with these calibrations.

    ``calibrations``: (camera id, calibration file, calibration) per camera. The error names
    the robots, the file and what is wrong: a level outside the calibrated currents, or levels
    too close for the room's range and noise (with the smallest ratio the room supports).
    Nothing to check for on/off codes.
    """
    levels = room_levels_ma(room.robots)
    if levels is None:
        return
    high, low = levels
    robots = ", ".join(r.id for r in room.robots)
    where = f"{room.path}: robots {robots}: identity_levels_ma {[high, low]}"
    worst: tuple[float, str, float] | None = None
    for camera_id, path, calibration in calibrations:
        if calibration.radiometric is None:
            continue
        currents = [float(c) for c in calibration.radiometric_info.get("currents_ma") or []]
        if currents:
            lo, hi = min(currents), max(currents)
            for level in levels:
                if not lo - CURRENT_TOLERANCE_MA <= level <= hi + CURRENT_TOLERANCE_MA:
                    raise ConfigError(
                        f"{where}: {level:g} mA is outside the currents {path} was calibrated "
                        f"at ({lo:g}-{hi:g} mA, camera {camera_id})"
                    )
        far = farthest_m(room, calibration.camera_model(path, camera_id).centre_m)
        needed = smallest_ratio(calibration, high, far)
        if worst is None or needed > worst[0]:
            worst = (needed, path, far)
    if worst is None:
        return
    needed, path, far = worst
    if high / low < needed:
        raise ConfigError(
            f"{where}: levels too close to tell apart (ratio {high / low:.3f}); the room "
            f"supports ratios from {needed:.3f} ({path}, at {far:.1f} m)"
        )
