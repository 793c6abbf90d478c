"""The response calibration's report as a PNG: the curves, the per-pair scores, the samples.

Three panels drawn with OpenCV: every scored inverse against grey level (log scale, so
relative differences show where radiometry feels them); the pair linearity error of each per
exposure pair (bars) with the overall figure in the legend; and the grey levels the stack
offers per exposure (a histogram line per frame over the well-exposed pixels), the samples
every fit drew from.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from space.calibration.response_calibrate import StackCalibration
from space.errors import CalibrationError

WIDTH, HEIGHT = 1500, 560
PANEL_W, PANEL_H = 400, 380
TOP, LEFT = 100, 70
COLOURS = {
    "space": (40, 40, 220),
    "debevec": (200, 120, 30),
    "robertson": (40, 160, 40),
    "linear": (130, 130, 130),
}
FONT = cv2.FONT_HERSHEY_SIMPLEX


def _text(image: np.ndarray, text: str, x: float, y: float, scale: float = 0.45) -> None:
    cv2.putText(image, text, (int(x), int(y)), FONT, scale, (20, 20, 20), 1, cv2.LINE_AA)


def _frame(image: np.ndarray, x0: int, title: str, xlabel: str, ylabel: str) -> None:
    cv2.rectangle(image, (x0, TOP), (x0 + PANEL_W, TOP + PANEL_H), (60, 60, 60), 1)
    _text(image, title, x0, TOP - 30, 0.55)
    _text(image, xlabel, x0 + PANEL_W // 2 - 40, TOP + PANEL_H + 38)
    _text(image, ylabel, x0, TOP - 8, 0.4)


def _polyline(image, xs, ys, colour, thickness=2) -> None:
    points = np.stack((xs, ys), axis=1).round().astype(np.int32)
    cv2.polylines(image, [points], False, colour, thickness, cv2.LINE_AA)


def _curves(image: np.ndarray, calib: StackCalibration, x0: int) -> None:
    _frame(
        image, x0, "inverse response g (log scale)", "grey level", "g, scaled to meet at mid-grey"
    )
    top = calib.fit.response.inverse.size - 1
    middle = top // 2
    anchor = float(calib.fit.response.inverse[middle])
    levels = np.arange(top + 1)
    xs = x0 + levels / top * PANEL_W
    low = -3.0
    for decade in range(0, -4, -1):
        y = TOP + (0 - decade) / -low * PANEL_H
        _text(image, f"1e{decade}", x0 - 42, y + 4, 0.38)
    for k, (name, fit) in enumerate(calib.scores().items()):
        # Scaled to the written inverse at mid-grey: only ratios matter to a response.
        table = fit.response.inverse
        scale = anchor / table[middle] if table[middle] > 0 and anchor > 0 else 1.0
        g = np.log10(np.clip(table * scale, 10**low, 1.0))
        ys = TOP + (-g) / -low * PANEL_H
        _polyline(image, xs, ys, COLOURS[name])
        label = f"{name}: {fit.pairs.overall:.4f}"
        _text(image, label, x0 + 10, TOP + 20 + 18 * k)
        cv2.line(
            image, (x0 + 160, TOP + 16 + 18 * k), (x0 + 190, TOP + 16 + 18 * k), COLOURS[name], 3
        )
    for tick in (0, top // 4, top // 2, 3 * top // 4, top):
        _text(image, str(tick), x0 + tick / top * PANEL_W - 10, TOP + PANEL_H + 18, 0.38)


def _pairs(image: np.ndarray, calib: StackCalibration, x0: int) -> None:
    _frame(image, x0, "linearity error per exposure pair", "exposure pair", "median |log error|")
    scored = {k: v for k, v in calib.scores().items() if k != "linear"}
    values = np.array([f.pairs.pairs for f in scored.values()], dtype=np.float64)
    finite = values[np.isfinite(values)]
    ceiling = max(float(finite.max()) * 1.1, 1e-3) if finite.size else 1.0
    count = values.shape[1]
    slot = PANEL_W / max(count, 1)
    width = slot * 0.8 / len(scored)
    for j in range(count):
        for k, name in enumerate(scored):
            value = values[k, j]
            if not np.isfinite(value):
                continue
            height = min(value / ceiling, 1.0) * PANEL_H
            left = x0 + j * slot + 0.1 * slot + k * width
            cv2.rectangle(
                image,
                (int(left), int(TOP + PANEL_H - height)),
                (int(left + width - 1), TOP + PANEL_H),
                COLOURS[name],
                -1,
            )
        _text(image, str(j + 1), x0 + (j + 0.45) * slot, TOP + PANEL_H + 18, 0.38)
    for fraction in (0.0, 0.5, 1.0):
        _text(image, f"{fraction * ceiling:.3f}", x0 - 50, TOP + (1 - fraction) * PANEL_H + 4, 0.38)
    for k, name in enumerate(scored):
        _text(image, name, x0 + PANEL_W - 110, TOP + 20 + 18 * k)
        cv2.line(
            image,
            (x0 + PANEL_W - 30, TOP + 16 + 18 * k),
            (x0 + PANEL_W - 8, TOP + 16 + 18 * k),
            COLOURS[name],
            3,
        )


def _samples(image: np.ndarray, calib: StackCalibration, frames: np.ndarray, x0: int) -> None:
    _frame(image, x0, "grey levels per exposure (the samples)", "grey level", "pixels (log)")
    top = calib.fit.response.inverse.size - 1
    bins = min(256, top + 1)
    counts = [
        np.bincount((f.ravel().astype(np.int64) * bins) // (top + 1), minlength=bins)
        for f in frames
    ]
    peak = np.log10(max(max(int(c.max()) for c in counts), 10))
    xs = x0 + (np.arange(bins) + 0.5) / bins * PANEL_W
    for j, c in enumerate(counts):
        shade = int(200 * j / max(len(counts) - 1, 1))
        ys = TOP + PANEL_H - np.log10(np.maximum(c, 1)) / peak * PANEL_H
        _polyline(image, xs, ys, (shade, 80, 220 - shade), 1)
    _text(image, "short exposures red, long blue", x0 + 10, TOP + 20)


def write_report(path: str | Path, calib: StackCalibration) -> Path:
    """Draw the report of ``calib`` into a PNG at ``path``."""
    image = np.full((HEIGHT, WIDTH, 3), 255, np.uint8)
    _curves(image, calib, LEFT)
    _pairs(image, calib, LEFT + PANEL_W + 80)
    _samples(image, calib, calib.stack.frames, LEFT + 2 * (PANEL_W + 80))
    verdict = "linear camera" if calib.is_linear else "not linear"
    _text(
        image,
        f"{calib.fit.method} ({calib.fit.model}), {len(calib.exposures_s)} exposures "
        f"{calib.exposures_s[0]:.4g}..{calib.exposures_s[-1]:.4g} s; {verdict}",
        LEFT,
        30,
        0.6,
    )
    for k, warning in enumerate(calib.warnings[:2]):
        _text(image, f"warning: {warning}", LEFT, HEIGHT - 30 + 16 * k, 0.4)
    out = Path(path)
    if not cv2.imwrite(str(out), image):
        raise CalibrationError(f"{out}: the report cannot be written")
    return out
