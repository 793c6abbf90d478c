"""The in-place fit's report: every sighting's range residual (radiometric range over the
triangulated distance, minus one) against distance, θc and θe, one colour per camera."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from space.calibration.report import COLOURS, _Axes, _canvas, _save, _span


def inplace_png(path: str | Path, result) -> Path:
    """Three panels of range residuals (%) from an :class:`InPlaceResult`."""
    s = result.sightings
    residual = np.full(s.slope.size, np.nan)
    for c, name in enumerate(s.cameras):
        sel = np.nonzero(s.of(c))[0]
        r = result.cameras[name]
        est = r.fit.model.distance_from_slope(
            s.slope[sel], s.current_ma[sel],
            gain=r.falloff.falloff(s.theta_c_rad[sel]) * result.emitter(s.theta_e_rad[sel]),
        )  # fmt: skip
        residual[sel] = 100 * (est.distance_m / s.distance_m[sel] - 1)
    ok = np.isfinite(residual)
    canvas = _canvas(1500, 560)
    y_range = _span(residual[ok])
    panels = (
        (s.distance_m, "distance (m)"),
        (np.degrees(s.theta_c_rad), "theta_c (deg)"),
        (np.degrees(s.theta_e_rad), "theta_e (deg)"),
    )
    rms = float(np.sqrt(np.mean(residual[ok] ** 2)))
    for i, (x, label) in enumerate(panels):
        x0 = 80 + 480 * i
        title = f"range residual, rms {rms:.2f} %" if i == 0 else f"m = {result.emitter.m:.3f}"
        ax = _Axes(canvas, (x0, 60, x0 + 400, 490), _span(x[ok]), y_range, title, label,
                   "range / d - 1 (%)")  # fmt: skip
        legend = []
        for c, name in enumerate(s.cameras):
            sel = s.of(c) & ok
            colour = COLOURS[c % len(COLOURS)]
            ax.points(x[sel], residual[sel], colour, radius=2)
            legend.append((name, colour))
        if i == 2:
            ax.legend(legend)
    return _save(path, canvas)
