"""The IRED's spot in every bracket of a calibration frame folder, measured as the camera node
measures it (:func:`space.spots.measure_bracket`): sub-pixel centroid with its σ, ΔE_r slope
with its σ, flags.

Calibration sessions show one IRED at a time; a bracket with no spot (the IRED out of view)
gives no observation, one with several keeps the brightest and says so in its flags.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from space.calibfile import MeasureSettings
from space.errors import CalibrationError
from space.frames import FrameFolder
from space.response import InverseResponse
from space.spots import measure_bracket

EXTRA_SPOTS_FLAG = "several_spots"


@dataclass(frozen=True)
class SpotObservation:
    """One camera's view of the IRED in one bracket (px, linear units per second)."""

    camera: str
    bracket: int
    timestamp_ns: int
    current_ma: float
    u_px: float
    v_px: float
    sigma_px: float
    slope: float
    sigma_slope: float
    flags: tuple[str, ...]
    distance_m: float | None = None
    extra: Mapping[str, str] = field(default_factory=dict)

    @property
    def has_slope(self) -> bool:
        return bool(np.isfinite(self.slope)) and "no_estimate" not in self.flags


def observe_folder(
    folder: FrameFolder,
    responses: Mapping[str, InverseResponse] | InverseResponse,
    *,
    roi_px: int | None = None,
    settings: MeasureSettings | None = None,
    reference_exposure_s: float | None = None,
    progress: Callable[[], None] | None = None,
) -> tuple[list[SpotObservation], list[tuple[str, int]]]:
    """Measure the spot of every ``(camera, bracket)``.

    ``responses``: one inverse response per camera id, or one for all. ``settings``: the
    calibration's measurement settings (its ROI side and whether the background is removed),
    so that slopes are measured as its k's were fitted; or ``roi_px`` alone (px, default 100)
    with the background removed. The reference exposure is each bracket's shortest unless
    given. Returns the observations and the ``(camera, bracket)`` pairs where no spot was
    found. ``progress`` is called once per bracket.
    """
    if settings is not None and roi_px is not None:
        raise CalibrationError(
            f"{folder.path}: give the ROI in the measurement settings or as roi_px, not both"
        )
    if settings is None:
        settings = MeasureSettings() if roi_px is None else MeasureSettings(roi_px=roi_px)
    observations: list[SpotObservation] = []
    missing: list[tuple[str, int]] = []
    for (camera, bracket), records in folder.brackets().items():
        if isinstance(responses, InverseResponse):
            response = responses
        elif camera in responses:
            response = responses[camera]
        else:
            raise CalibrationError(
                f"{folder.path}: frames of camera {camera!r} but no response for it "
                f"(have {', '.join(sorted(responses)) or 'none'})"
            )
        t = np.array([r.exposure_s for r in records])
        if len(t) < 2:
            raise CalibrationError(
                f"{folder.path}: bracket {bracket} of camera {camera!r} has {len(t)} frame; "
                "a bracket needs the reference exposure and at least one longer one"
            )
        t_r = float(t.min()) if reference_exposure_s is None else reference_exposure_s
        frames = [folder.load(r) for r in records]
        result = measure_bracket(
            frames, t, response, reference_exposure_s=t_r, roi_px=settings.roi_px,
            subtract_background=settings.subtract_background,
        )  # fmt: skip
        if progress is not None:
            progress()
        if not result.spots:
            missing.append((camera, bracket))
            continue
        spot = result.spots[0]
        flags = spot.flags + ((EXTRA_SPOTS_FLAG,) if len(result.spots) > 1 else ())
        first = records[0]
        observations.append(
            SpotObservation(
                camera=camera,
                bracket=bracket,
                timestamp_ns=(records[0].timestamp_ns + records[-1].timestamp_ns) // 2,
                current_ma=first.current_ma,
                u_px=spot.u_px,
                v_px=spot.v_px,
                sigma_px=spot.sigma_px,
                slope=spot.slope,
                sigma_slope=spot.sigma_slope,
                flags=flags,
                distance_m=first.distance_m,
                extra=dict(first.extra),
            )
        )
    return observations, missing
