"""Calibrating a camera's response from its stack, scored beside OpenCV's on the same stack.

What ``space calibrate response`` does: fit the chosen method (the project's curve by
default, or a camera declared linear), fit OpenCV's Debevec and Robertson and a linear inverse
on the same stack, score all four by the pair linearity error (median over the well-exposed
pixels of consecutive exposures of ``|log(g(M_long)/g(M_short)) - log(t_long/t_short)|``,
per pair and overall), test whether a linear inverse fits as well as the curve (then the
camera is linear, and said to be), and warn when the written inverse is worse than the better
peer or poor in itself. A stack in which too many pixels disagree with the exposure ratio
under the fitted inverse (a moving scene) is refused.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from space.calibration._response_checks import check_still
from space.calibration._response_pairs import grey_limits
from space.calibration._response_peers import PEERS, dark_level
from space.calibration._response_stack import Stack
from space.calibration.response import ResponseFit, fit_stack, prepare_stack
from space.errors import CalibrationError

# A linear inverse "fits as well as any curve" when its score is within this factor (plus
# LINEAR_SLACK) of the curve's.
LINEAR_TOLERANCE = 1.1
LINEAR_SLACK = 0.002
# Above this overall pair error an inverse leaves the stack visibly non-linear (5 %).
POOR_SCORE = 0.05


@dataclass(frozen=True, eq=False)
class StackCalibration:
    """``fit``: the inverse written; ``curve``: the project's curve; ``linear``: the linear
    inverse; ``peers``: OpenCV's fits by name (8-bit stacks only); ``is_linear``: whether the
    linear inverse fits as well as the curve; ``warnings`` (about the inverse written) and
    ``notes`` (peers that could not be compared): one line each; ``names``: the
    frames' labels sorted by exposure; ``exposures_s``: their times; ``stack``: the checked
    grey stack, sorted by exposure."""

    fit: ResponseFit
    curve: ResponseFit
    linear: ResponseFit
    peers: dict[str, ResponseFit]
    is_linear: bool
    warnings: tuple[str, ...]
    notes: tuple[str, ...]
    names: tuple[str, ...]
    exposures_s: tuple[float, ...]
    stack: Stack

    @property
    def best_peer(self) -> tuple[str, ResponseFit] | None:
        if not self.peers:
            return None
        return min(self.peers.items(), key=lambda item: item[1].pairs.overall)

    def scores(self) -> dict[str, ResponseFit]:
        """Every scored inverse by name, the written one as ``"space"``."""
        return {"space": self.fit, **self.peers, "linear": self.linear}

    def info(self) -> dict[str, object]:
        """What the calibration file keeps beside the table."""
        summary = {k: v for k, v in self.fit.summary().items() if k not in ("bits",)}
        summary.pop("saturation_level", None)
        return {
            **summary,
            "linear_camera": self.is_linear,
            "linear_black_level": self.linear.black_level,
            "warnings": list(self.warnings),
            "notes": list(self.notes),
            "linearity_pixels": list(self.fit.pairs.pixels),
            "peers": {
                name: {"linearity_error": f.pairs.overall, "pairs": list(f.pairs.pairs)}
                for name, f in {**self.peers, "linear": self.linear}.items()
            },
        }

    def lines(self) -> list[str]:
        """The per-pair and overall scores as a table, then the linear test and warnings."""
        scored = self.scores()
        head = f"{'exposure pair (s)':<24}" + "".join(f"{n:>11}" for n in scored) + "     pixels"
        rows = [head]
        t, pixels = self.exposures_s, self.fit.pairs.pixels
        for j in range(len(t) - 1):
            label = f"{t[j]:.4g} -> {t[j + 1]:.4g}"
            cells = "".join(f"{f.pairs.pairs[j]:>11.4f}" for f in scored.values())
            rows.append(f"{label:<24}{cells}{pixels[j]:>11d}")
        overall = "".join(f"{f.pairs.overall:>11.4f}" for f in scored.values())
        rows.append(f"{'overall':<24}{overall}{sum(pixels):>11d}")
        verdict = "linear" if self.is_linear else "not linear"
        rows.append(
            f"linearity test: the camera is {verdict} (a linear inverse, black level "
            f"{self.linear.black_level:.1f}, scores {self.linear.pairs.overall:.4f}; the "
            f"curve {self.curve.pairs.overall:.4f})"
        )
        rows.extend(f"note: {n}" for n in self.notes)
        rows.extend(f"warning: {w}" for w in self.warnings)
        return rows


def _warnings(
    fit: ResponseFit, curve: ResponseFit, linear: ResponseFit, peers, declared_linear: bool
) -> list[str]:
    said = []
    ours = fit.pairs.overall
    if peers:
        name, best = min(peers.items(), key=lambda item: item[1].pairs.overall)
        if ours > best.pairs.overall:
            worse = 100 * (ours / best.pairs.overall - 1)
            said.append(
                f"this inverse's linearity error {ours:.4f} is {worse:.0f} % worse than "
                f"OpenCV {name.capitalize()}'s {best.pairs.overall:.4f} on the same stack"
            )
    if ours > POOR_SCORE:
        said.append(
            f"poor fit: linearised exposures disagree with their ratio by {100 * ours:.1f} % "
            f"(median), above {100 * POOR_SCORE:g} %"
        )
    if declared_linear and linear.pairs.overall > LINEAR_TOLERANCE * curve.pairs.overall + (
        LINEAR_SLACK
    ):
        said.append(
            f"declared linear, but a curve fits the stack better ({curve.pairs.overall:.4f} "
            f"against {linear.pairs.overall:.4f})"
        )
    return said


def calibrate_stack(
    images: Sequence[np.ndarray],
    exposures_s: Sequence[float],
    names: Sequence[str] = (),
    *,
    linear: bool = False,
    dark: np.ndarray | None = None,
    black_level: float | None = None,
    method: str = "spline",
    seed: int = 0,
) -> StackCalibration:
    """Fit, score against the peers, test linearity; see the module docstring.

    ``linear``: the camera is declared linear (the linear inverse is written), with its
    black level from ``black_level`` (grey levels), a ``dark`` frame, or the stack.
    ``method``: otherwise the method written ("spline", the project's; or a peer's name).
    Raises :class:`CalibrationError` for a stack no inverse can be fitted to.
    """
    order = np.argsort(np.asarray(exposures_s, dtype=np.float64), kind="stable")
    labels = tuple(names[j] for j in order) if len(names) == len(order) else ()
    stack = prepare_stack(images, exposures_s, names)
    if dark is not None and black_level is None:
        black_level = dark_level(dark)
    curve = fit_stack(stack, method="spline", seed=seed)
    line = fit_stack(stack, method="linear", black_level=black_level, seed=seed)
    peers, notes = {}, []
    for name in PEERS if stack.bits == 8 else ():
        try:
            peers[name] = fit_stack(stack, method=name, seed=seed)
        except CalibrationError as exc:  # a peer failing is its own result, not the stack's
            notes.append(f"OpenCV {name.capitalize()}: {exc}")
    if stack.bits != 8:
        notes.append("OpenCV's Debevec and Robertson take 8-bit stacks only: not compared")
    fits = {"spline": curve, "linear": line, **peers}
    fit = line if linear else fits.get(method) or fit_stack(stack, method=method, seed=seed)
    # Whether the scene moved is the stack's property: judged under its most linear inverse.
    best = min((curve, line, *peers.values()), key=lambda f: f.pairs.overall)
    check_still(best.response.inverse, stack, *grey_limits(stack.bits), labels)
    is_linear = line.pairs.overall <= LINEAR_TOLERANCE * curve.pairs.overall + LINEAR_SLACK
    return StackCalibration(
        fit=fit,
        curve=curve,
        linear=line,
        peers=peers,
        is_linear=is_linear,
        warnings=tuple(_warnings(fit, curve, line, peers, linear)),
        notes=tuple(notes),
        names=labels,
        exposures_s=tuple(float(t) for t in stack.exposures_s),
        stack=stack,
    )
