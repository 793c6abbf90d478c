"""``space calibrate check --live``: which camera of a running room needs its radiometry refitted.

The fusion node reports in its status, per camera, the median ratio of the camera's
radiometric ranges to the ranges the positions solved with other cameras' bearings predict
(``range_ratios``, see :mod:`space.fusion.range_check`). A camera whose ratio is off 1 by more
than the tolerance reads every distance that much long (or short): its emitter drifted, its
lens got dirty or its exposure changed, and its radiometric calibration wants refitting. A
camera with fewer than ``min_samples`` samples is not judged.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from space.messages import FusionStatus

TOLERANCE = 0.02  # |ratio − 1| a camera may show before it is reported
MIN_SAMPLES = 20  # samples before a camera's ratio is judged


@dataclass(frozen=True)
class CameraVerdict:
    """One camera's ratio (None: no samples), samples and ``state``: ok, refit or few."""

    camera: str
    ratio: float | None
    samples: int
    state: str

    def line(self) -> str:
        if self.state == "few":
            return f"{self.camera}: too few samples ({self.samples} < {MIN_SAMPLES})"
        assert self.ratio is not None
        head = f"{self.camera}: ratio {self.ratio:.4f} over {self.samples} samples"
        if self.state == "ok":
            return f"{head}: ok"
        percent = abs(self.ratio - 1.0) * 100.0
        way = "long" if self.ratio > 1.0 else "short"
        return f"{head}: refit radiometry of {self.camera}: ranges {percent:.1f} % {way}"


def verdicts(
    status: FusionStatus,
    cameras: Sequence[str],
    *,
    tolerance: float = TOLERANCE,
    min_samples: int = MIN_SAMPLES,
) -> list[CameraVerdict]:
    """A verdict for each of ``cameras`` (the room's) from one fusion status."""
    ratios = dict(status.range_ratios or {})
    samples = dict(status.range_samples or {})
    out = []
    for camera in cameras:
        ratio, count = ratios.get(camera), samples.get(camera, 0)
        if ratio is None or count < min_samples:
            state = "few"
        else:
            state = "ok" if abs(ratio - 1.0) <= tolerance else "refit"
        out.append(CameraVerdict(camera, ratio, count, state))
    return out
