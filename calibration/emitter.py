"""Emitter files: one IRED model's radiation pattern P(θe), shared by every robot that carries it.

The pattern belongs to the IRED, not to a camera, so it lives in its own small TOML file
(proposed to be referenced from a robot's config as ``emitter = "emitters/sfh4250.toml"``):

    schema = "space.emitter/1"
    name = "SFH 4250"
    [pattern]
    model = "cos^m"
    m = 1.0
    half_angle_deg = 60.0
    source = "calibrated"      # or "datasheet"

``m`` is what the nodes use; ``half_angle_deg`` says the same thing in datasheet terms. A file
made from the datasheet alone (:func:`datasheet_emitter`) is the fallback when no emitter sweep
was captured.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomli_w

from space.calibration.offaxis import EmitterFit
from space.errors import CalibrationError
from space.offaxis import EmitterPattern

EMITTER_SCHEMA = "space.emitter/1"
SOURCES = ("calibrated", "datasheet")


@dataclass(frozen=True)
class EmitterFile:
    """An IRED model's pattern and where it came from (``info``: fit figures)."""

    pattern: EmitterPattern
    half_angle_deg: float
    source: str
    name: str = ""
    info: dict[str, Any] = field(default_factory=dict)


def datasheet_emitter(half_angle_deg: float, name: str = "") -> EmitterFile:
    """The cos^m pattern that halves at the datasheet's ``half_angle_deg``."""
    return EmitterFile(
        EmitterPattern.from_half_angle(half_angle_deg), half_angle_deg, "datasheet", name
    )


def calibrated_emitter(fit: EmitterFit, name: str = "") -> EmitterFile:
    return EmitterFile(fit.pattern, fit.half_angle_deg, "calibrated", name, fit.info())


def write_emitter(path: str | Path, emitter: EmitterFile) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    extra = {k: v for k, v in emitter.info.items() if k not in ("model", "m", "half_angle_deg")}
    doc = {
        "schema": EMITTER_SCHEMA,
        "name": emitter.name,
        "pattern": {
            "model": "cos^m",
            "m": float(emitter.pattern.m),
            "half_angle_deg": float(emitter.half_angle_deg),
            "source": emitter.source,
            **extra,
        },
    }
    p.write_text(tomli_w.dumps(doc))
    return p


def read_emitter(path: str | Path) -> EmitterFile:
    """Load an emitter file; problems are one-line CalibrationErrors naming the key."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise CalibrationError(f"{p}: emitter file does not exist") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{p}: not valid TOML ({exc})") from None
    if data.get("schema") != EMITTER_SCHEMA:
        raise CalibrationError(
            f"{p}: schema is {data.get('schema')!r}, expected {EMITTER_SCHEMA!r}"
        )
    sec = data.get("pattern")
    if not isinstance(sec, dict):
        raise CalibrationError(f"{p}: missing [pattern] section")
    if sec.get("model") != "cos^m":
        raise CalibrationError(f"{p} [pattern].model: {sec.get('model')!r} is not 'cos^m'")
    m = sec.get("m")
    if isinstance(m, bool) or not isinstance(m, (int, float)):
        raise CalibrationError(f"{p} [pattern].m: expected a number, got {m!r}")
    source = sec.get("source", "calibrated")
    if source not in SOURCES:
        raise CalibrationError(f"{p} [pattern].source: {source!r} is not one of {SOURCES}")
    pattern = EmitterPattern(float(m))
    half = float(sec.get("half_angle_deg", 0.0)) or _half_angle(pattern)
    info = {k: v for k, v in sec.items() if k not in ("model", "m", "half_angle_deg", "source")}
    return EmitterFile(pattern, half, source, str(data.get("name", "")), info)


def _half_angle(pattern: EmitterPattern) -> float:
    import math

    return math.degrees(math.acos(0.5 ** (1.0 / pattern.m))) if pattern.m > 0 else 90.0
