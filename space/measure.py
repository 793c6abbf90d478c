"""Measure every bracket of a frame folder with a camera's calibration (on-axis, one spot)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from space.bracket import locate_single_spot, spot_radiometry
from space.calibfile import CameraCalibration
from space.frames import FrameFolder


@dataclass(frozen=True)
class BracketMeasurement:
    """One bracket's result; ``distance_m``/``sigma_m`` are None when there is no estimate."""

    camera: str
    bracket: int
    timestamp_ns: int
    current_ma: float
    u_px: float
    v_px: float
    distance_m: float | None
    sigma_m: float | None
    distances_m: tuple[float | None, ...]
    exposures_s: tuple[float, ...]
    slope: float | None
    flags: tuple[str, ...]
    true_distance_m: float | None = None

    def to_json(self) -> dict:
        return {
            "camera": self.camera,
            "bracket": self.bracket,
            "timestamp_ns": self.timestamp_ns,
            "current_ma": self.current_ma,
            "distance_m": self.distance_m,
            "sigma_m": self.sigma_m,
            "u_px": self.u_px,
            "v_px": self.v_px,
            "flags": list(self.flags),
            "exposures_s": list(self.exposures_s),
            "distances_m": list(self.distances_m),
            "slope": self.slope,
            "true_distance_m": self.true_distance_m,
        }


def _opt(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def measure_folder(
    folder: FrameFolder, calib: CameraCalibration, calib_path: str = "calibration"
) -> list[BracketMeasurement]:
    """One :class:`BracketMeasurement` per ``(camera, bracket)`` of ``folder``, in file order."""
    response = calib.require_response(calib_path)
    model = calib.require_radiometric(calib_path)
    settings = calib.settings
    folder.check_reference(model.reference_exposure_s)
    results = []
    for (camera, bracket), records in folder.brackets().items():
        images = [folder.load(r) for r in records]
        t = np.array([r.exposure_s for r in records])
        current = records[0].current_ma
        spot = locate_single_spot(images, t, response, settings.roi_px)
        rad = spot_radiometry(
            spot.linear,
            spot.saturated,
            t,
            spot.box,
            current,
            model,
            combine=settings.combine,
            subtract_background=settings.subtract_background,
            area_px=settings.roi_px**2,
            centre_px=(spot.u_px, spot.v_px),
        )
        flags = rad.flags + (("clipped",) if spot.clipped else ())
        mid_ns = (records[0].timestamp_ns + records[-1].timestamp_ns) // 2
        results.append(
            BracketMeasurement(
                camera=camera,
                bracket=bracket,
                timestamp_ns=mid_ns,
                current_ma=current,
                u_px=spot.u_px,
                v_px=spot.v_px,
                distance_m=_opt(rad.distance_m),
                sigma_m=_opt(rad.sigma_m),
                distances_m=tuple(_opt(x) for x in rad.distances_m),
                exposures_s=tuple(float(x) for x in t),
                slope=_opt(rad.slope),
                flags=flags,
                true_distance_m=records[0].distance_m,
            )
        )
    return results
