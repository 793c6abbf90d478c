"""The visualisation module: what the room, cameras, robots and truth look like in a recording,
the timelines, files valid wherever their writer stopped, and reading recordings back."""

from __future__ import annotations

import dataclasses
import os
import struct
import subprocess
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rerun.chunk import RrdReader
from rerun_bindings import check_for_rrd_footer
from scipy.spatial.transform import Rotation

from space.apps.bench.recorder import truth_message, write_synthetic_room
from space.config import load_room
from space.messages import Observation, Position, encode, observations_key, truth_key
from space.messages import Spot as MessageSpot
from space.viz import (
    CAPTURE_TIMELINE,
    POSE_FROM_CALIBRATION,
    POSE_FROM_SIM,
    Recording,
    RoomLogger,
    RrdAppender,
    Sinks,
    VizError,
    finalise_rrd,
    read_config,
    read_raw,
    rerun_cli,
    scene_from_room,
    stream_messages,
)
from space.viz.drawing import History, covariance_ellipsoid

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "deploy" / "room.example.toml"


# ----------------------------------------------------------------------------- pure helpers


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(
        lambda q: np.linalg.norm(q) > 0.1
    ),
    st.lists(st.floats(1e-8, 1e-2), min_size=3, max_size=3),
)
def test_covariance_ellipsoid_reproduces_the_covariance(q: list, variances: list) -> None:
    R = Rotation.from_quat(np.array(q) / np.linalg.norm(q)).as_matrix()
    cov = R @ np.diag(variances) @ R.T
    half_sizes, quaternion = covariance_ellipsoid(cov, 3.0)
    assert np.linalg.norm(quaternion) == pytest.approx(1.0)
    axes = Rotation.from_quat(quaternion).as_matrix()
    rebuilt = axes @ np.diag((half_sizes / 3.0) ** 2) @ axes.T
    np.testing.assert_allclose(rebuilt, cov, atol=1e-12 + 1e-9 * max(variances))


def test_history_thins_keeps_a_window_and_interpolates() -> None:
    history = History(keep_s=1.0, spacing_s=0.1)
    for i in range(40):  # every 50 ms
        history.add(i * 50_000_000, np.array([i * 0.05, 0.0, 0.0]))
    points = history.points()
    assert len(points) == 11  # one per 100 ms over the last second
    np.testing.assert_allclose(points[-1], [39 * 0.05, 0, 0])
    assert points[0][0] >= 39 * 0.05 - 1.0 - 1e-9
    middle = history.at(1_825_000_000, 200_000_000)
    assert middle is not None and middle[0] == pytest.approx(1.825)
    assert history.at(5_000_000_000, 200_000_000) is None


# ----------------------------------------------------------------------------- the scene


def test_scene_takes_calibrated_poses_and_labels_sim_truth_poses(tmp_path: Path) -> None:
    example = load_room(EXAMPLE)
    calibrated = write_synthetic_room(example, tmp_path)
    uncalibrated = [  # whatever calibration files lie beside the example config
        dataclasses.replace(c, calibration=tmp_path / "none" / f"{c.id}.toml")
        for c in example.cameras[1:]
    ]
    only_cam0 = dataclasses.replace(example, cameras=(calibrated.cameras[0], *uncalibrated))
    scene = scene_from_room(only_cam0)
    sources = {c.model.id: c.pose_source for c in scene.cameras}
    assert sources == {
        "cam0": POSE_FROM_CALIBRATION,
        "cam1": POSE_FROM_SIM,
        "cam2": POSE_FROM_SIM,
        "cam3": POSE_FROM_SIM,
    }
    assert scene.cameras[1:], "nothing to check"
    for cam in scene.cameras[1:]:
        source = example.camera(cam.model.id).source
        # The sim camera sits where the config says and looks at its target.
        np.testing.assert_allclose(cam.model.centre_m, source.position_m)
        pixel, visible = cam.model.project(np.array([source.look_at_m]))
        k = cam.model.intrinsics
        assert visible[0]
        np.testing.assert_allclose(pixel[0], [k.cx, k.cy], atol=1e-6)


# ----------------------------------------------------------------------------- a recording


def observation(room: str, camera: str, t_ns: int, pixels: list) -> Observation:
    spots = tuple(
        MessageSpot(u, v, 0.1, (0.0, 0.0, 1.0), 0.1, 1.0, 0.0, 3.0, 0.01, 5.0) for u, v in pixels
    )
    return Observation(room, camera, 0, t_ns, 0.002, (0.009,), False, spots)


def position(room: str, robot: str, t_ns: int, p: tuple, cameras: tuple) -> Position:
    return Position(room, robot, 1, t_ns, p, np.eye(3) * 1e-6, (0.0, 0.0, 0.0), cameras, True)


def columns(path: Path, entity: str) -> dict[str, list]:
    """Every component and timeline column logged at ``entity`` (rows joined in order)."""
    out: dict[str, list] = {}
    for chunk in RrdReader(path).stream().filter(content=entity):
        batch = chunk.to_record_batch()
        for name in batch.schema.names[1:]:
            column = batch.column(name)
            if pa.types.is_timestamp(column.type) or pa.types.is_duration(column.type):
                column = column.cast(pa.int64())
            out.setdefault(name, []).extend(column.to_pylist())
    return out


def room_logger(tmp_path: Path, name: str):
    """The synthetic example room, its scene, a recording to ``name`` and a logger that has
    logged the scene: (room, scene, rrd path, recording, logger)."""
    room = write_synthetic_room(load_room(EXAMPLE), tmp_path)
    scene = scene_from_room(room)
    rrd = tmp_path / name
    recording = Recording(scene, Sinks(rrd=rrd))
    logger = RoomLogger(recording.stream, scene)
    logger.log_scene()
    return room, scene, rrd, recording, logger


@pytest.fixture()
def logged(tmp_path: Path) -> dict:
    room, scene, rrd, recording, logger = room_logger(tmp_path, "viz.rrd")
    logger.log_config(room)
    cam0 = scene.cameras[0].model
    target = np.array([3.0, 2.5, 0.3])
    pixel = cam0.project(target[None, :])[0][0]
    t0 = 5_000_000_000  # a simulated clock: 5 s
    obs = observation("demo", "cam0", t0, [tuple(pixel + np.array([0.3, -0.4]))])
    logger.handle(observations_key("demo", "cam0"), encode(obs), 10)
    logger.handle(truth_key("demo"), truth_message("demo", t0, {"alpha": target + 0.002}), 20)
    pos = position("demo", "alpha", t0, tuple(target), ("cam0", "cam1"))
    logger.handle("space/demo/robots/alpha/position", encode(pos), 30)
    later = position("demo", "alpha", t0 + 40_000_000, tuple(target), ("cam0",))
    logger.handle("space/demo/robots/alpha/position", encode(later), 40)
    logger.handle("space/demo/robots/alpha/position", b"{broken", 50)
    logger.handle("space/demo/cameras/cam0/preview", b"not a png", 60)
    # bravo appears much later: alpha, silent for longer than stale_s, is cleared.
    t1 = t0 + 10_000_000_000
    logger.handle(
        "space/demo/robots/bravo/position",
        encode(position("demo", "bravo", t1, (1.0, 1.0, 0.25), ("cam0",))),
        70,
    )
    logger.flush()
    recording.close(finalise=False)  # as a recorder leaves it before it stops
    return {"rrd": rrd, "room": room, "scene": scene, "logger": logger, "t0": t0, "t1": t1}


def test_cameras_are_posed_pinholes_looking_where_the_calibration_says(logged: dict) -> None:
    assert logged["scene"].cameras, "nothing to check"
    for cam in logged["scene"].cameras:
        got = columns(logged["rrd"], f"/world/cameras/{cam.model.id}")
        R = np.array(got["Transform3D:mat3x3"][0]).reshape(3, 3, order="F")
        t = np.array(got["Transform3D:translation"][0]).reshape(3)
        np.testing.assert_allclose(R, cam.model.pose.R_world_from_cam, atol=1e-6)
        np.testing.assert_allclose(t, cam.model.centre_m, atol=1e-6)
        # The optical axis (camera +z, OpenCV) points down into the room, towards its centre.
        axis = R[:, 2]
        to_centre = np.array([3.0, 2.5, 0.0]) - t
        assert axis @ to_centre / np.linalg.norm(to_centre) > 0.9
        k = cam.model.intrinsics
        assert got["Pinhole:resolution"][0] == [[k.width, k.height]]
        outline = columns(logged["rrd"], f"/world/cameras/{cam.model.id}/image")
        assert outline["Boxes2D:half_sizes"][0] == [[k.width / 2, k.height / 2]]


def test_positions_spots_truth_and_plots_are_drawn_on_the_capture_timeline(logged: dict) -> None:
    rrd, t0 = logged["rrd"], logged["t0"]
    points = columns(rrd, "/world/robots/alpha/position")
    assert points[CAPTURE_TIMELINE] == [t0, t0 + 40_000_000]  # a duration: simulated clock
    np.testing.assert_allclose(points["Points3D:positions"][0], [[3.0, 2.5, 0.3]])
    spots = columns(rrd, "/world/cameras/cam0/spots")
    assert spots["Boxes2D:labels"][0] == ["3.00 m"]
    assert len(spots["Boxes2D:half_sizes"][0]) == len(spots["Boxes2D:centers"][0])  # all drawn
    rays = columns(rrd, "/world/robots/alpha/rays")
    assert len(rays["LineStrips3D:strips"][0]) == 2  # from cam0 and cam1
    error = columns(rrd, "/plots/error_mm/alpha")
    # Truth at the same capture time only: none for the second position.
    assert error["Scalars:scalars"] == [pytest.approx([1e3 * np.sqrt(3) * 0.002])]
    residual = columns(rrd, "/plots/residual_px/alpha")
    assert residual["Scalars:scalars"][0] == pytest.approx([0.5], abs=1e-6)
    cameras = columns(rrd, "/plots/cameras/alpha")
    assert cameras["Scalars:scalars"] == [[2.0], [1.0]]


def test_a_robot_silent_for_longer_than_stale_s_is_cleared(logged: dict) -> None:
    cleared = columns(logged["rrd"], "/world/robots/alpha")
    assert cleared[CAPTURE_TIMELINE] == [logged["t0"] + 40_000_000 + 2_000_000_000]


def test_bad_messages_are_kept_raw_and_counted(logged: dict) -> None:
    logger = logged["logger"]
    assert logger.bad == 2 and logger.counts["bad"] == 2
    raw = read_raw(logged["rrd"])
    assert [m.payload for m in raw if m.timestamp_ns is None] == [b"{broken", b"not a png"]
    assert [m.received_ns for m in raw] == [10, 20, 30, 40, 50, 60, 70]


def test_the_recording_keeps_the_room_config_and_calibrations(logged: dict) -> None:
    files = read_config(logged["rrd"])
    assert set(files) == {"room.toml"} | {f"calibration/cam{i}.toml" for i in range(4)}
    assert logged["room"].cameras, "nothing to check"
    for cam in logged["room"].cameras:
        assert files[f"calibration/{cam.id}.toml"] == cam.calibration.read_text()


def test_epoch_clocks_make_the_capture_timeline_a_timestamp(tmp_path: Path) -> None:
    room = load_room(EXAMPLE)
    rrd = tmp_path / "epoch.rrd"
    recording = Recording(scene_from_room(room), Sinks(rrd=rrd))
    logger = RoomLogger(recording.stream, scene_from_room(room))
    t = 1_765_000_000_000_000_000
    logger.handle(
        "space/demo/robots/alpha/position",
        encode(position("demo", "alpha", t, (1.0, 1.0, 0.3), ())),
        t,
    )
    logger.flush()
    recording.close()
    entity = "/world/robots/alpha/position"
    chunks = list(RrdReader(rrd).stream().filter(content=entity, is_static=False))
    assert chunks, f"no temporal chunk of {entity} in the recording"
    for chunk in chunks:
        column = chunk.to_record_batch().column(CAPTURE_TIMELINE)
        assert pa.types.is_timestamp(column.type)
        assert column.cast(pa.int64()).to_pylist() == [t]


def test_a_truncated_recording_is_read_up_to_its_last_complete_message(logged: dict) -> None:
    whole = read_raw(logged["rrd"])
    cut = logged["rrd"].with_name("cut.rrd")
    data = logged["rrd"].read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.8)])
    with pytest.raises(RuntimeError):
        list(RrdReader(cut).stream())
    part = read_raw(cut)
    assert 0 < len(part) <= len(whole)
    assert set(part) <= set(whole)


def rrd_verify(path: Path) -> subprocess.CompletedProcess:
    cmd = [*rerun_cli(), "rrd", "verify", str(path)]
    env = {**os.environ, "RERUN_TELEMETRY_ENABLED": "false"}
    return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=60)


@pytest.fixture(scope="module")
def flushed(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A recording flushed after every ten positions, left as a killed recorder leaves it."""
    folder = tmp_path_factory.mktemp("flushed")
    room = load_room(EXAMPLE)
    rrd = folder / "flushed.rrd"
    recording = Recording(scene_from_room(room), Sinks(rrd=rrd))
    logger = RoomLogger(recording.stream, scene_from_room(room))
    logger.log_scene()
    logger.log_config(room)
    recording.flush()
    head_bytes = rrd.stat().st_size
    payloads = []
    for i in range(60):
        pos = position("demo", "alpha", 10**9 + i * 40_000_000, (1.0, 2.0, 0.01 * i), ("cam0",))
        payloads.append(encode(pos))
        logger.handle("space/demo/robots/alpha/position", payloads[-1], i)
        if i % 10 == 9:
            logger.flush()
            recording.flush()
    recording.close(finalise=False)
    return {"rrd": rrd, "head_bytes": head_bytes, "payloads": payloads}


@pytest.mark.slow
def test_a_file_cut_anywhere_after_its_head_verifies_and_reads_up_to_the_cut(
    flushed: dict, tmp_path: Path
) -> None:
    data = flushed["rrd"].read_bytes()
    head = flushed["head_bytes"]
    # Where a writer killed inside a write leaves the file: anywhere after the head.
    for cut in (head, head + 7, head + (len(data) - head) // 3 + 5, len(data) - 1, len(data)):
        part = tmp_path / f"cut-{cut}.rrd"
        part.write_bytes(data[:cut])
        done = rrd_verify(part)
        assert done.returncode == 0, (cut, done.stderr)
        got = [m.payload for m in read_raw(part)]
        assert got == flushed["payloads"][: len(got)]
        if cut == len(data):
            assert len(got) == 60
    assert RrdReader(flushed["rrd"]).blueprints(), "the default blueprint is in the head"


@pytest.mark.slow
def test_a_finalised_file_is_one_stream_whose_footer_indexes_every_chunk(
    flushed: dict, tmp_path: Path
) -> None:
    final = tmp_path / "final.rrd"
    final.write_bytes(flushed["rrd"].read_bytes())
    assert not check_for_rrd_footer(str(final))  # the continuation has none while recording
    finalise_rrd(final)
    assert check_for_rrd_footer(str(final))
    assert rrd_verify(final).returncode == 0
    reader = RrdReader(final)
    assert reader.blueprints() and len(reader.recordings()) == 1
    assert [m.payload for m in read_raw(final)] == flushed["payloads"]


def test_only_complete_rrd_streams_are_appended(tmp_path: Path) -> None:
    with pytest.raises(VizError, match="not an RRD stream"):
        stream_messages(b"PNG\x00" * 8)
    path = tmp_path / "x.rrd"
    appender = RrdAppender(path)
    header = b"RRF2" + bytes(8)
    cut_in_a_message = header + struct.pack("<QQ", 2, 100) + bytes(10)
    without_end = header + struct.pack("<QQ", 2, 4) + bytes(4)
    for stream in (cut_in_a_message, without_end):
        with pytest.raises(VizError, match="RRD"):
            appender.write(stream)
    assert not path.exists()


def test_per_frame_observations_are_drawn_each_at_its_frame_time(tmp_path: Path) -> None:
    """A camera publishing per-frame observations (1.2): each frame's spots at its own capture
    time, a reference frame's without a range."""
    _, _, rrd, recording, logger = room_logger(tmp_path, "frames.rrd")
    t0 = 5_000_000_000
    whole = observation("demo", "cam0", t0, [(600.0, 500.0)])
    bare = dataclasses.replace(whole.spots[0], distance_m=None, sigma_m=None)
    for index, (t, spot) in enumerate([(t0, bare), (t0 + 16_500_000, whole.spots[0])]):
        frame = dataclasses.replace(
            whole, timestamp_ns=t, spots=(spot,), frame_index=index, frame_count=4,
            frame_exposure_s=0.002 if index == 0 else 0.009, span_ns=2_000_000,
        )  # fmt: skip
        logger.handle(observations_key("demo", "cam0"), encode(frame), 10 + index)
    logger.flush()
    recording.close(finalise=False)
    spots = columns(rrd, "/world/cameras/cam0/spots")
    assert spots[CAPTURE_TIMELINE] == [t0, t0 + 16_500_000]
    assert spots["Boxes2D:labels"] == [["no range"], ["3.00 m"]]
