"""PNG reports a person can look at after each procedure, drawn with OpenCV alone.

- :func:`figure2_png`: the paper's Figure 2, measured and modelled ΔE_r against Δt per drive
  current at one calibration distance;
- :func:`reprojection_png`: reprojection residuals across the image (arrows, magnified);
- :func:`camera_residuals_png`: per camera, the distribution of reprojection errors;
- :func:`falloff_png`: measured relative transmission and the fitted V(θc);
- :func:`coverage_png`: the image cells a camera calibration's points cover, per-view RMS and the
  views left out.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np

from space.errors import CalibrationError

WHITE = (255, 255, 255)
BLACK = (0, 0, 0)
GREY = (190, 190, 190)
COLOURS = ((200, 80, 30), (40, 140, 40), (30, 60, 200), (150, 40, 150), (20, 150, 170))
FONT = cv2.FONT_HERSHEY_SIMPLEX


class _Axes:
    """A plot area mapping data (x, y) to canvas pixels, with ticks and labels."""

    def __init__(self, canvas, box, x_range, y_range, title, x_label, y_label):
        self.canvas = canvas
        self.x0, self.y0, self.x1, self.y1 = box
        self.xr = x_range if x_range[1] > x_range[0] else (x_range[0], x_range[0] + 1)
        self.yr = y_range if y_range[1] > y_range[0] else (y_range[0], y_range[0] + 1)
        cv2.rectangle(canvas, (self.x0, self.y0), (self.x1, self.y1), BLACK, 1)
        for i in range(6):
            fx = self.xr[0] + i * (self.xr[1] - self.xr[0]) / 5
            fy = self.yr[0] + i * (self.yr[1] - self.yr[0]) / 5
            px, _ = self.to_px(fx, self.yr[0])
            _, py = self.to_px(self.xr[0], fy)
            cv2.line(canvas, (px, self.y0), (px, self.y1), GREY, 1)
            cv2.line(canvas, (self.x0, py), (self.x1, py), GREY, 1)
            cv2.putText(canvas, f"{fx:.3g}", (px - 18, self.y1 + 18), FONT, 0.4, BLACK, 1)
            cv2.putText(canvas, f"{fy:.3g}", (self.x0 - 60, py + 4), FONT, 0.4, BLACK, 1)
        cv2.rectangle(canvas, (self.x0, self.y0), (self.x1, self.y1), BLACK, 1)
        cv2.putText(canvas, title, (self.x0, self.y0 - 12), FONT, 0.55, BLACK, 1)
        cv2.putText(
            canvas, x_label, ((self.x0 + self.x1) // 2 - 40, self.y1 + 40), FONT, 0.45, BLACK, 1
        )
        cv2.putText(canvas, y_label, (self.x0 - 60, self.y0 - 30 + 14), FONT, 0.45, BLACK, 1)

    def to_px(self, x: float, y: float) -> tuple[int, int]:
        u = self.x0 + (x - self.xr[0]) / (self.xr[1] - self.xr[0]) * (self.x1 - self.x0)
        v = self.y1 - (y - self.yr[0]) / (self.yr[1] - self.yr[0]) * (self.y1 - self.y0)
        return round(u), round(v)

    def points(self, xs, ys, colour, radius=3) -> None:
        for x, y in zip(xs, ys, strict=True):
            cv2.circle(self.canvas, self.to_px(x, y), radius, colour, -1, cv2.LINE_AA)

    def line(self, xs, ys, colour, thickness=2) -> None:
        pts = np.array([self.to_px(x, y) for x, y in zip(xs, ys, strict=True)], dtype=np.int32)
        cv2.polylines(self.canvas, [pts], False, colour, thickness, cv2.LINE_AA)

    def legend(self, entries: Sequence[tuple[str, tuple[int, int, int]]]) -> None:
        for i, (text, colour) in enumerate(entries):
            y = self.y0 + 20 + 18 * i
            cv2.circle(self.canvas, (self.x1 - 150, y - 4), 5, colour, -1)
            cv2.putText(self.canvas, text, (self.x1 - 138, y), FONT, 0.45, BLACK, 1)


def _canvas(width: int = 800, height: int = 560) -> np.ndarray:
    return np.full((height, width, 3), 255, dtype=np.uint8)


def _save(path: str | Path, image: np.ndarray) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(p), image):
        raise CalibrationError(f"{p}: the report cannot be written")
    return p


def _span(values: np.ndarray, pad: float = 0.05) -> tuple[float, float]:
    lo, hi = float(np.nanmin(values)), float(np.nanmax(values))
    d = (hi - lo) or abs(hi) or 1.0
    return lo - pad * d, hi + pad * d


def figure2_png(path: str | Path, calibration, distance_m: float) -> Path:
    """Paper Figure 2 from a :class:`RadiometricCalibration` at one calibration distance."""
    rows = calibration.figure2(distance_m)
    dt_ms = np.array([r["dt_s"] for r in rows]) * 1e3
    measured = np.array([r["measured"] for r in rows])
    modelled = np.array([r["modelled"] for r in rows])
    currents = np.array([r["current_ma"] for r in rows])
    canvas = _canvas()
    ax = _Axes(
        canvas, (90, 60, 770, 490), _span(dt_ms), _span(np.concatenate([measured, modelled])),
        f"differential model at d = {distance_m:g} m: measured (dots), modelled (lines)",
        "t_n - t_r (ms)", "dE_r",
    )  # fmt: skip
    legend = []
    for i, current in enumerate(np.unique(currents)):
        colour = COLOURS[i % len(COLOURS)]
        sel = currents == current
        order = np.argsort(dt_ms[sel])
        ax.line(dt_ms[sel][order], modelled[sel][order], colour)
        ax.points(dt_ms[sel], measured[sel], colour)
        legend.append((f"Pe = {current:g} mA", colour))
    ax.legend(legend)
    return _save(path, canvas)


def reprojection_png(
    path: str | Path,
    points_px: np.ndarray,
    residuals_px: np.ndarray,
    width: int,
    height: int,
    title: str = "reprojection residuals",
) -> Path:
    """Arrows from each point (N, 2) px along its residual (N, 2) px, magnified, over the
    image area, coloured green (small) to red (large)."""
    scale = 0.5
    # At least as wide as the title line, which a 640 px image's half would cut.
    canvas_w = max(round(width * scale) + 20, 600)
    canvas = np.full((round(height * scale) + 70, canvas_w, 3), 255, np.uint8)
    x0, y0 = 10, 50
    cv2.rectangle(canvas, (x0, y0), (x0 + round(width * scale), y0 + round(height * scale)), BLACK)
    norms = np.linalg.norm(residuals_px, axis=1)
    top = max(float(np.percentile(norms, 99)) if norms.size else 0.0, 1e-6)
    gain = 40.0 / top
    for p, r, n in zip(points_px, residuals_px, norms, strict=True):
        a = (round(x0 + p[0] * scale), round(y0 + p[1] * scale))
        b = (round(a[0] + r[0] * gain), round(a[1] + r[1] * gain))
        level = min(n / top, 1.0)
        colour = (0, round(200 * (1 - level)), round(255 * level))
        cv2.arrowedLine(canvas, a, b, colour, 1, cv2.LINE_AA, tipLength=0.25)
    rms = float(np.sqrt(np.mean(norms**2))) if norms.size else math.nan
    text = f"{title}: {norms.size} points, rms {rms:.3f} px, arrows x{gain:.0f}"
    cv2.putText(canvas, text, (x0, 30), FONT, 0.5, BLACK, 1)
    return _save(path, canvas)


def camera_residuals_png(path: str | Path, residuals: Mapping[str, np.ndarray]) -> Path:
    """Per camera: sorted reprojection error magnitudes (px) against their quantile."""
    canvas = _canvas()
    norms = {
        c: np.sort(np.linalg.norm(np.asarray(r).reshape(-1, 2), axis=1))
        for c, r in residuals.items()
    }
    top = max([float(n.max()) for n in norms.values() if n.size] or [1.0])
    ax = _Axes(canvas, (90, 60, 770, 490), (0.0, 1.0), (0.0, top * 1.05),
               "reprojection error per camera", "quantile", "error (px)")  # fmt: skip
    legend = []
    for i, (camera, n) in enumerate(norms.items()):
        if not n.size:
            continue
        colour = COLOURS[i % len(COLOURS)]
        q = (np.arange(n.size) + 0.5) / n.size
        ax.line(q, n, colour)
        rms = float(np.sqrt(np.mean(n**2)))
        legend.append((f"{camera}: rms {rms:.3f}", colour))
    ax.legend(legend)
    return _save(path, canvas)


def falloff_png(path: str | Path, fit) -> Path:
    """Measured relative transmission against θc and the fitted V(θc) (a :class:`FalloffFit`)."""
    theta_deg = np.degrees(fit.theta_rad)
    canvas = _canvas()
    grid = np.linspace(0.0, float(fit.theta_rad.max()), 100)
    v = fit.falloff(grid)
    ax = _Axes(canvas, (90, 60, 770, 490), (0.0, float(theta_deg.max()) * 1.05),
               _span(np.concatenate([fit.relative, v])),
               f"camera falloff V(theta_c): rms {100 * fit.rms_rel:.2f} %",
               "theta_c (deg)", "V")  # fmt: skip
    ax.line(np.degrees(grid), v, COLOURS[2])
    ax.points(theta_deg, fit.relative, COLOURS[0])
    return _save(path, canvas)


def coverage_png(path: str | Path, result) -> Path:
    """An :class:`~calibration.intrinsics.IntrinsicsResult`'s coverage and views: the image
    area cut into cells (shaded where some point fell), the used points, each used view's RMS
    as a bar, and the views left out with their reasons."""
    from space.calibration.intrinsics import COVERAGE_CELLS

    k = result.intrinsics
    scale = min(520 / k.width, 400 / k.height)
    w, h = round(k.width * scale), round(k.height * scale)
    used = result.used
    canvas = np.full((max(h + 90, 150 + 18 * len(result.views)), w + 420, 3), 255, np.uint8)
    x0, y0 = 10, 50
    nx, ny = COVERAGE_CELLS
    pts = result.points_px
    for i in range(nx):
        for j in range(ny):
            u0, u1 = i * k.width / nx, (i + 1) * k.width / nx
            v0, v1 = j * k.height / ny, (j + 1) * k.height / ny
            inside = (pts[:, 0] >= u0) & (pts[:, 0] < u1) & (pts[:, 1] >= v0) & (pts[:, 1] < v1)
            if inside.any():
                a = (x0 + round(u0 * scale), y0 + round(v0 * scale))
                b = (x0 + round(u1 * scale), y0 + round(v1 * scale))
                cv2.rectangle(canvas, a, b, (225, 240, 225), -1)
    cv2.rectangle(canvas, (x0, y0), (x0 + w, y0 + h), BLACK)
    for p in pts:
        centre = (x0 + round(p[0] * scale), y0 + round(p[1] * scale))
        cv2.circle(canvas, centre, 2, COLOURS[2], -1, cv2.LINE_AA)
    cv2.putText(canvas, f"{result.board}", (x0, 20), FONT, 0.45, BLACK, 1)
    cv2.putText(canvas, f"{len(pts)} points of {len(used)} views, coverage "
                f"{100 * result.coverage:.0f} % of {nx}x{ny} cells, rms {result.rms_px:.3f} px",
                (x0, 40), FONT, 0.45, BLACK, 1)  # fmt: skip
    bx = x0 + w + 20
    top = max([v.rms_px for v in used] or [1.0])
    cv2.putText(canvas, "per-view rms (px)", (bx, y0 - 4), FONT, 0.45, BLACK, 1)
    for n, view in enumerate(result.views):
        y = y0 + 8 + 18 * n
        label = view.name[:18]
        cv2.putText(canvas, label, (bx, y + 10), FONT, 0.4, BLACK, 1)
        if view.used:
            length = round(200 * view.rms_px / top)
            cv2.rectangle(canvas, (bx + 150, y), (bx + 150 + length, y + 12), COLOURS[0], -1)
            cv2.putText(canvas, f"{view.rms_px:.3f}", (bx + 155 + length, y + 10), FONT, 0.35,
                        BLACK, 1)  # fmt: skip
        else:
            cv2.putText(canvas, f"left out: {view.reason}"[:40], (bx + 150, y + 10), FONT, 0.35,
                        (30, 30, 200), 1)  # fmt: skip
    return _save(path, canvas)
