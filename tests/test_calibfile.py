"""Calibration files: round trip and named errors."""

import numpy as np
import pytest

from space.calibfile import CameraCalibration, MeasureSettings, read_calibration, write_calibration
from space.errors import CalibrationError
from space.geometry import Intrinsics, Pose
from space.offaxis import EmitterPattern, Falloff
from space.radiometry import DifferentialModel
from space.response import InverseResponse


def _calib():
    inverse = np.linspace(0, 1, 256) ** 2.2
    model = DifferentialModel(
        k=np.array([1.5e3, 2.0e2, 0.5, 3.0]),
        covariance=np.diag([4.0, 1.0, 1e-3, 1e-2]),
        reference_exposure_s=0.002,
        rms_residual=1e-4,
        rel_model_sigma=0.002,
    )
    return CameraCalibration(
        camera="cam0",
        response=InverseResponse(8, inverse),
        response_info={"method": "polynomial"},
        radiometric=model,
        settings=MeasureSettings(roi_px=64, subtract_background=False, combine="slope"),
    )


def test_round_trip(tmp_path):
    path = write_calibration(tmp_path / "cam0.toml", _calib())
    back = read_calibration(path)
    original = _calib()
    assert back.camera == "cam0" and back.created
    np.testing.assert_array_equal(back.response.inverse, original.response.inverse)
    assert back.response.bits == 8 and back.response.saturation_level == 255
    np.testing.assert_array_equal(back.radiometric.k, original.radiometric.k)
    np.testing.assert_array_equal(back.radiometric.covariance, original.radiometric.covariance)
    assert back.radiometric.reference_exposure_s == 0.002
    assert back.settings == original.settings
    assert back.response_info["method"] == "polynomial"
    text = path.read_text()
    assert 'schema = "space.calibration/1"' in text and "[response]" in text


def test_response_only_file_and_missing_sections(tmp_path):
    path = write_calibration(tmp_path / "r.toml", CameraCalibration(response=_calib().response))
    calib = read_calibration(path)
    assert calib.radiometric is None
    with pytest.raises(CalibrationError, match=r"r\.toml: no \[radiometric\] section"):
        calib.require_radiometric(path)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda s: s.replace("bits = 8", "bits = 7"), r"inverse has 256 values, 128 expected"),
        (lambda s: s.replace("k3 = ", "kk3 = "), r"\[radiometric\]: missing key 'k3'"),
        (lambda s: s.replace('"space.calibration/1"', '"space.calibration/9"'), "newer"),
        (lambda s: s.replace('"space.calibration/1"', '"other"'), "expected 'space.calibration/1'"),
        (lambda s: s.replace("roi_px = 64", 'roi_px = "big"'), r"\[radiometric\]"),
        (lambda s: s + "\n[[[", "not valid TOML"),
    ],
)
def test_malformed_files_name_the_key(tmp_path, edit, message):
    path = write_calibration(tmp_path / "c.toml", _calib())
    path.write_text(edit(path.read_text()))
    with pytest.raises(CalibrationError, match=message):
        read_calibration(path)


def test_decreasing_inverse_is_refused():
    with pytest.raises(CalibrationError, match="not non-decreasing"):
        InverseResponse(8, np.linspace(1, 0, 256))


def test_missing_file(tmp_path):
    with pytest.raises(CalibrationError, match="does not exist"):
        read_calibration(tmp_path / "none.toml")


def test_geometry_and_falloff_sections_round_trip(tmp_path):
    intrinsics = Intrinsics(900.0, 901.0, 640.5, 511.5, np.array([-0.2, 0.05, 1e-4, -1e-4, 0.0]),
                            1280, 1024)  # fmt: skip
    pose = Pose.look_at(np.array([0.2, 0.2, 2.8]), np.array([3.0, 2.5, 0.0]))
    calib = _calib().with_(
        falloff=Falloff(np.array([-0.4, 0.05])),
        intrinsics=intrinsics,
        intrinsics_info={"rms_px": 0.12},
        extrinsics=pose,
    )
    back = read_calibration(write_calibration(tmp_path / "c.toml", calib))
    model = back.camera_model(tmp_path / "c.toml", "cam0")
    np.testing.assert_array_equal(model.intrinsics.K, intrinsics.K)
    np.testing.assert_array_equal(model.intrinsics.distortion, intrinsics.distortion)
    np.testing.assert_allclose(model.pose.R_world_from_cam, pose.R_world_from_cam, atol=1e-15)
    np.testing.assert_array_equal(model.pose.t_world_from_cam, pose.t_world_from_cam)
    assert back.intrinsics_info["rms_px"] == 0.12
    assert float(back.falloff(0.5)) == pytest.approx(1 - 0.4 * 0.25 + 0.05 * 0.0625)
    with pytest.raises(CalibrationError, match=r"no \[extrinsics\] section"):
        back.with_(extrinsics=None).camera_model("c.toml")


def test_offaxis_models():
    assert float(Falloff(np.zeros(0))(0.7)) == 1.0
    pattern = EmitterPattern.from_half_angle(60.0)
    assert float(pattern(np.radians(60.0))) == pytest.approx(0.5)
    assert float(pattern(0.0)) == 1.0 and float(pattern(np.radians(100))) == 0.0
    with pytest.raises(CalibrationError, match="half-angle"):
        EmitterPattern.from_half_angle(95.0)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (
            lambda s: s.replace("roi_px = 64", 'roi_px = "big"'),
            r"\[radiometric\]\.roi_px: expected",
        ),
        (
            lambda s: s.replace("subtract_background = false", 'subtract_background = "no"'),
            r"\[radiometric\]\.subtract_background: expected true or false",
        ),
        (lambda s: s.replace("bits = 8", "bits = 8.0"), r"\[response\]\.bits: expected an integer"),
    ],
)
def test_typed_reads_name_the_section_and_key(tmp_path, edit, message):
    path = write_calibration(tmp_path / "c.toml", _calib())
    path.write_text(edit(path.read_text()))
    with pytest.raises(CalibrationError, match=message) as info:
        read_calibration(path)
    assert str(info.value).startswith(str(path)) and "\n" not in str(info.value)
