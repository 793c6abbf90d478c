"""Radiometric calibration: fit the differential model (eq. 4) from space.calibration captures.

Input is a frame folder of brackets of an on-axis IRED at known distances (``distance_m``
column) and drive currents, each bracket holding the reference exposure ``t_r`` and several
``t_n``. Every unsaturated ``t_n`` gives one sample ``(Δt, Pe, d, ΔE_r)``; k1, k3, k5, k6
come from a least-squares fit over all samples; the relative scatter around the fit that
remains becomes part of every later distance's uncertainty. The ROI border's level against
exposure time is recorded too (median and spread over the brackets), so measurements can tell
when the room's background has changed since calibration.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from space.bracket import locate_single_spot, reference_index
from space.calibfile import MeasureSettings
from space.errors import CalibrationError
from space.frames import FrameFolder
from space.radiometry import (
    DifferentialFit,
    DifferentialModel,
    accumulated_irradiance,
    fit_differential,
    slope_through_origin,
)
from space.response import InverseResponse


@dataclass(frozen=True, eq=False)
class CalibrationSamples:
    """All samples, (N,) each: Δt (s), Pe (mA), d (m), ΔE_r, and the E_r variance of ΔE_r."""

    dt_s: np.ndarray
    current_ma: np.ndarray
    distance_m: np.ndarray
    delta_e: np.ndarray
    variance: np.ndarray
    bracket: np.ndarray
    excluded: tuple[str, ...]
    border_slopes: np.ndarray


@dataclass(frozen=True, eq=False)
class RadiometricCalibration:
    fit: DifferentialFit
    samples: CalibrationSamples
    reference_exposure_s: float

    @property
    def model(self) -> DifferentialModel:
        return self.fit.model

    def figure2(self, distance_m: float) -> list[dict[str, float]]:
        """Modelled and measured ΔE_r against Δt at one calibration distance (paper Fig. 2)."""
        s = self.samples
        pick = np.isclose(s.distance_m, distance_m, atol=1e-6)
        if not pick.any():
            raise CalibrationError(f"no calibration samples at {distance_m} m")
        modelled = self.model.delta_e(s.dt_s[pick], s.current_ma[pick], s.distance_m[pick])
        return [
            {"current_ma": float(c), "dt_s": float(dt), "measured": float(m), "modelled": float(p)}
            for c, dt, m, p in zip(
                s.current_ma[pick], s.dt_s[pick], s.delta_e[pick], modelled, strict=True
            )
        ]


def collect_samples(
    folder: FrameFolder,
    response: InverseResponse,
    settings: MeasureSettings,
    reference_exposure_s: float | None = None,
) -> tuple[CalibrationSamples, float]:
    """ΔE_r samples from every bracket of ``folder``; returns them and the reference t_r."""
    brackets = folder.brackets()
    if reference_exposure_s is None:
        reference_exposure_s = min(min(r.exposure_s for r in fr) for fr in brackets.values())
    folder.check_reference(reference_exposure_s)
    rows: list[tuple[float, float, float, float, float, int]] = []
    excluded: list[str] = []
    border_slopes: list[float] = []
    for (camera, bracket), records in brackets.items():
        missing = [r for r in records if r.distance_m is None]
        if missing:
            raise CalibrationError(
                f"{folder.path}: line {missing[0].line} has no distance_m; calibration captures "
                "need the true distance of every bracket"
            )
        images = [folder.load(r) for r in records]
        t = np.array([r.exposure_s for r in records])
        spot = locate_single_spot(images, t, response, settings.roi_px)
        ref = reference_index(t, reference_exposure_s)
        rois = [
            accumulated_irradiance(
                lin,
                sat,
                spot.box,
                subtract_background=settings.subtract_background,
                area_px=settings.roi_px**2,
                centre_px=(spot.u_px, spot.v_px),
                exclude_radius_px=settings.roi_px / 4,
            )
            for lin, sat in zip(spot.linear, spot.saturated, strict=True)
        ]
        if rois[ref].saturated:
            excluded.append(f"camera {camera} bracket {bracket}: reference frame saturated")
            continue
        longer = [i for i in range(len(rois)) if i != ref and not rois[i].saturated]
        if longer:
            border_slopes.append(
                slope_through_origin(
                    t[longer] - t[ref],
                    np.array([rois[i].border_level - rois[ref].border_level for i in longer]),
                )[0]
            )
        for i, (rec, roi) in enumerate(zip(records, rois, strict=True)):
            if i == ref:
                continue
            if roi.saturated:
                excluded.append(
                    f"camera {camera} bracket {bracket}: {rec.file} saturated "
                    f"({roi.saturated} px), left out"
                )
                continue
            rows.append(
                (
                    rec.exposure_s - t[ref],
                    rec.current_ma,
                    float(rec.distance_m),
                    roi.e_r - rois[ref].e_r,
                    roi.variance + rois[ref].variance,
                    bracket,
                )
            )
    if not rows:
        raise CalibrationError(f"{folder.path}: no usable calibration samples")
    a = np.array(rows, dtype=np.float64)
    samples = CalibrationSamples(
        dt_s=a[:, 0],
        current_ma=a[:, 1],
        distance_m=a[:, 2],
        delta_e=a[:, 3],
        variance=a[:, 4],
        bracket=a[:, 5].astype(int),
        excluded=tuple(excluded),
        border_slopes=np.array(border_slopes),
    )
    return samples, reference_exposure_s


def calibrate_radiometric(
    folder: FrameFolder,
    response: InverseResponse,
    settings: MeasureSettings | None = None,
    reference_exposure_s: float | None = None,
) -> RadiometricCalibration:
    """Fit eq. 4 to a calibration frame folder."""
    settings = settings or MeasureSettings()
    samples, t_r = collect_samples(folder, response, settings, reference_exposure_s)
    if len(np.unique(samples.distance_m)) < 2 or len(np.unique(samples.current_ma)) < 2:
        raise CalibrationError(
            f"{folder.path}: calibration needs at least two distances and two drive currents "
            f"(has {len(np.unique(samples.distance_m))} and {len(np.unique(samples.current_ma))})"
        )
    fit = fit_differential(
        samples.dt_s,
        samples.current_ma,
        samples.distance_m,
        samples.delta_e,
        reference_exposure_s=t_r,
        variance=samples.variance,
    )
    slopes = samples.border_slopes
    centre = float(np.median(slopes))
    spread = 1.4826 * float(np.median(np.abs(slopes - centre)))
    model = replace(fit.model, border_slope_per_s=centre, border_slope_sigma=spread)
    fit = replace(fit, model=model)
    return RadiometricCalibration(fit=fit, samples=samples, reference_exposure_s=t_r)
