"""Per-camera calibration files: versioned TOML (design §6).

One file per camera holds every number its node needs. Sections are optional so that each
calibration step can write what it produced and later steps add to the same file:

- ``[response]``: the inverse response lookup table (``bits``, ``inverse``, one value per
  grey level, relative irradiance);
- ``[radiometric]``: the differential model (k1, k3, k5, k6, covariance, residuals) and the
  measurement settings it was calibrated with (ROI size, background handling, combination);
- ``[falloff]``: the camera's off-axis falloff V(θc) (``coefficients`` of θ², θ⁴, …, and
  optionally a table ``table_theta_rad``, ``table_value`` that then is the falloff);
- ``[intrinsics]``: ``fx, fy, cx, cy, distortion`` (OpenCV k1, k2, p1, p2, k3), ``width``,
  ``height`` and the calibration's ``rms_px``;
- ``[extrinsics]``: ``R_world_from_cam`` (3×3) and ``t_world_from_cam`` (3, metres: the
  camera centre in the room), with the calibration's ``rms_px``.

Each section may carry further keys (residuals, uncertainties, provenance) that are kept in
the section's ``*_info`` dict.

Files only grow: readers ignore sections and keys they do not know.
"""

from __future__ import annotations

import datetime as _dt
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
import tomli_w

from space.errors import CalibrationError, SpaceError
from space.geometry import CameraModel, Intrinsics, Pose
from space.offaxis import FILE_KEYS as FALLOFF_KEYS
from space.offaxis import Falloff
from space.radiometry import DifferentialModel
from space.response import InverseResponse
from space.validate import Table, array, boolean, integer, number, string

SCHEMA = "space.calibration/1"


@dataclass(frozen=True)
class MeasureSettings:
    """How E_r is measured; calibration and measurement must use the same settings."""

    roi_px: int = 100
    subtract_background: bool = True
    combine: str = "mean"

    def __post_init__(self) -> None:
        if self.roi_px < 8:
            raise CalibrationError(f"radiometric.roi_px must be at least 8, got {self.roi_px}")
        if self.combine not in ("mean", "slope"):
            raise CalibrationError(
                f"radiometric.combine must be 'mean' or 'slope', got {self.combine!r}"
            )


@dataclass(frozen=True)
class CameraCalibration:
    camera: str = ""
    response: InverseResponse | None = None
    response_info: dict[str, Any] = field(default_factory=dict)
    radiometric: DifferentialModel | None = None
    radiometric_info: dict[str, Any] = field(default_factory=dict)
    settings: MeasureSettings = MeasureSettings()
    falloff: Falloff | None = None
    falloff_info: dict[str, Any] = field(default_factory=dict)
    intrinsics: Intrinsics | None = None
    intrinsics_info: dict[str, Any] = field(default_factory=dict)
    extrinsics: Pose | None = None
    extrinsics_info: dict[str, Any] = field(default_factory=dict)
    created: str = ""

    def require_response(self, path: Path | str) -> InverseResponse:
        if self.response is None:
            raise CalibrationError(f"{path}: no [response] section (run space calibrate response)")
        return self.response

    def require_radiometric(self, path: Path | str) -> DifferentialModel:
        if self.radiometric is None:
            raise CalibrationError(
                f"{path}: no [radiometric] section (run space calibrate radiometric)"
            )
        return self.radiometric

    def camera_model(self, path: Path | str, camera_id: str | None = None) -> CameraModel:
        """Intrinsics and extrinsics as a CameraModel; names the missing section otherwise."""
        if self.intrinsics is None:
            raise CalibrationError(
                f"{path}: no [intrinsics] section (run space calibrate intrinsics)"
            )
        if self.extrinsics is None:
            raise CalibrationError(
                f"{path}: no [extrinsics] section (run space calibrate extrinsics)"
            )
        return CameraModel(camera_id or self.camera, self.intrinsics, self.extrinsics)

    def with_(self, **changes: Any) -> CameraCalibration:
        return replace(self, **changes)


class _Section(Table):
    """A section of a calibration file: errors name it as ``<file> [section].key``; the keys
    it does not read are kept (:meth:`rest`), not refused."""

    error = CalibrationError

    def fail(self, key: str | None, what: str) -> NoReturn:
        raise CalibrationError(f"{self.file} [{self.where}]{'.' + key if key else ''}: {what}")

    def missing(self, key: str) -> NoReturn:
        raise CalibrationError(f"{self.file} [{self.where}]: missing key {key!r}")

    def built(self, make: Callable[[], Any]) -> Any:
        """``make()``, its errors (the model's own checks) named as this section's."""
        try:
            return make()
        except (ValueError, TypeError, SpaceError) as exc:
            self.fail(None, str(exc))


_NUMBERS = array(number)
_ROWS = array(_NUMBERS)


def _read_response(t: _Section) -> tuple[InverseResponse, dict[str, Any]]:
    bits = t.get("bits", integer)
    table = np.asarray(t.get("inverse", _NUMBERS), dtype=np.float64)
    saturation = t.get("saturation_level", integer, -1)
    return t.built(lambda: InverseResponse(bits, table, saturation)), t.rest()


def _read_radiometric(t: _Section) -> tuple[DifferentialModel, MeasureSettings, dict[str, Any]]:
    k = [t.get(name, number) for name in ("k1", "k3", "k5", "k6")]
    covariance = np.asarray(t.get("covariance", _ROWS), dtype=np.float64)
    reference = t.get("reference_exposure_s", number)
    extra = {
        name: t.get(name, number, 0.0)
        for name in ("rms_residual", "rel_model_sigma", "border_slope_per_s", "border_slope_sigma")
    }
    roi_px = t.get("roi_px", integer, 100)
    subtract = t.get("subtract_background", boolean, True)
    combine = t.get("combine", string, "mean")
    model = t.built(
        lambda: DifferentialModel(
            k=np.array(k), covariance=covariance, reference_exposure_s=reference, **extra
        )
    )
    settings = t.built(lambda: MeasureSettings(roi_px, subtract, combine))
    return model, settings, t.rest()


def _read_falloff(t: _Section) -> tuple[Falloff, dict[str, Any]]:
    t.get("coefficients", _NUMBERS)
    falloff = t.built(lambda: Falloff.from_file_keys(t.data))
    return falloff, {k: v for k, v in t.data.items() if k not in FALLOFF_KEYS}


def _read_intrinsics(t: _Section) -> tuple[Intrinsics, dict[str, Any]]:
    values = {name: t.get(name, number) for name in ("fx", "fy", "cx", "cy")}
    distortion = np.asarray(t.get("distortion", _NUMBERS), dtype=np.float64)
    width, height = t.get("width", integer), t.get("height", integer)
    intrinsics = t.built(
        lambda: Intrinsics(**values, distortion=distortion, width=width, height=height)
    )
    return intrinsics, t.rest()


def _read_extrinsics(t: _Section) -> tuple[Pose, dict[str, Any]]:
    rotation = np.asarray(t.get("R_world_from_cam", _ROWS), dtype=np.float64)
    centre = np.asarray(t.get("t_world_from_cam", _NUMBERS), dtype=np.float64)
    return t.built(lambda: Pose(rotation, centre)), t.rest()


def read_calibration(path: str | Path) -> CameraCalibration:
    """Load a calibration file; every problem is a one-line CalibrationError naming the key."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise CalibrationError(f"{p}: calibration file does not exist") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{p}: not valid TOML ({exc})") from None
    schema = data.get("schema", "")
    if not isinstance(schema, str) or not schema.startswith("space.calibration/"):
        raise CalibrationError(f"{p}: schema is {schema!r}, expected {SCHEMA!r}")
    if schema != SCHEMA:
        raise CalibrationError(f"{p}: schema {schema!r} is newer than this version reads")
    calib = CameraCalibration(
        camera=str(data.get("camera", "")), created=str(data.get("created", ""))
    )
    if "response" in data:
        response, info = _read_response(_Section(p, "response", data["response"]))
        calib = calib.with_(response=response, response_info=info)
    if "radiometric" in data:
        model, settings, info = _read_radiometric(_Section(p, "radiometric", data["radiometric"]))
        calib = calib.with_(radiometric=model, radiometric_info=info, settings=settings)
    if "falloff" in data:
        falloff, info = _read_falloff(_Section(p, "falloff", data["falloff"]))
        calib = calib.with_(falloff=falloff, falloff_info=info)
    if "intrinsics" in data:
        intrinsics, info = _read_intrinsics(_Section(p, "intrinsics", data["intrinsics"]))
        calib = calib.with_(intrinsics=intrinsics, intrinsics_info=info)
    if "extrinsics" in data:
        pose, info = _read_extrinsics(_Section(p, "extrinsics", data["extrinsics"]))
        calib = calib.with_(extrinsics=pose, extrinsics_info=info)
    return calib


def _defined(info: dict[str, Any]) -> dict[str, Any]:
    """TOML has no null: keys whose value is None are left out."""
    return {k: v for k, v in info.items() if v is not None}


def calibration_to_toml(calib: CameraCalibration) -> str:
    """Serialise to TOML text (sections in a fixed order)."""
    doc: dict[str, Any] = {
        "schema": SCHEMA,
        "camera": calib.camera,
        "created": calib.created or _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }
    if calib.response is not None:
        r = calib.response
        doc["response"] = {
            "bits": r.bits,
            "saturation_level": r.saturation_level,
            **_defined(calib.response_info),
            "inverse": [float(x) for x in r.inverse],
        }
    if calib.radiometric is not None:
        m, s = calib.radiometric, calib.settings
        doc["radiometric"] = {
            "reference_exposure_s": m.reference_exposure_s,
            "pe_unit": "current_ma",
            **dict(zip(("k1", "k3", "k5", "k6"), (float(x) for x in m.k), strict=True)),
            "covariance": [[float(x) for x in row] for row in m.covariance],
            "rms_residual": m.rms_residual,
            "rel_model_sigma": m.rel_model_sigma,
            "border_slope_per_s": m.border_slope_per_s,
            "border_slope_sigma": m.border_slope_sigma,
            "roi_px": s.roi_px,
            "subtract_background": s.subtract_background,
            "combine": s.combine,
            **{k: v for k, v in _defined(calib.radiometric_info).items() if k != "pe_unit"},
        }
    if calib.falloff is not None:
        doc["falloff"] = {
            "model": calib.falloff.model,
            **{k: v for k, v in _defined(calib.falloff_info).items() if k != "model"},
            **calib.falloff.file_keys(),
        }
    if calib.intrinsics is not None:
        i = calib.intrinsics
        doc["intrinsics"] = {
            "fx": i.fx,
            "fy": i.fy,
            "cx": i.cx,
            "cy": i.cy,
            "distortion": [float(x) for x in i.distortion],
            "width": i.width,
            "height": i.height,
            **_defined(calib.intrinsics_info),
        }
    if calib.extrinsics is not None:
        e = calib.extrinsics
        doc["extrinsics"] = {
            "R_world_from_cam": [[float(x) for x in row] for row in e.R_world_from_cam],
            "t_world_from_cam": [float(x) for x in e.t_world_from_cam],
            **_defined(calib.extrinsics_info),
        }
    return tomli_w.dumps(doc)


def write_calibration(path: str | Path, calib: CameraCalibration) -> Path:
    """Write atomically (a partial file never replaces a good one)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(calibration_to_toml(calib))
    tmp.replace(p)
    return p
