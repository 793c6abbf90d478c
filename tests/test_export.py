"""``space export``: a recording's positions as ROS 2 messages in MCAP, read back by the
``mcap_ros2`` reader (its own schema parser and CDR decoder, not rosbags' writer path), and as
CSV; a recording without positions and a missing extra are one line each."""

from __future__ import annotations

import csv
import subprocess
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from demo_support import reference_run
from test_rosmsg import position

from space.apps.cli import main as cli_main
from space.apps.export import CSV_FIELDS
from space.config import load_room
from space.messages import CameraStatus, Position, decode, encode, position_key
from space.nodes.recorder import main as recorder_main
from space.rosmsg import covariance_6x6, stamp_ns
from space.transport import LocalBus
from space.viz import Sinks, iter_raw, read_raw

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "deploy" / "room.example.toml"


def record(folder: Path, positions: Sequence[Position]) -> Path:
    """A recording (by the recorder's main) of a camera status and ``positions``."""
    room = load_room(EXAMPLE)
    bus = LocalBus()
    rrd = folder / "session.rrd"
    stop, ready = threading.Event(), threading.Event()
    thread = threading.Thread(
        target=lambda: recorder_main(
            room, bus, Sinks(rrd=rrd, flush_s=0.2), stop_event=stop, on_ready=lambda r: ready.set()
        )
    )
    thread.start()
    assert ready.wait(20)
    status = CameraStatus(room.room, "cam0", 1, "ok", 10, 5, 0, None, "sim")
    bus.publish("space/demo/cameras/cam0/status", encode(status))
    for pos in positions:
        bus.publish(position_key(pos.room, pos.robot), encode(pos))
    stop.set()
    thread.join(60)
    return rrd


def recording_positions(rrd: Path) -> list[Position]:
    out = [decode(m.payload, Position) for m in iter_raw(read_raw(rrd), ("position",))]
    return sorted(out, key=lambda p: (p.timestamp_ns, p.robot))


def mcap_messages(path: Path) -> dict[str, list]:
    """topic -> [(schema, message record, decoded message)], in log-time order."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            out.setdefault(channel.topic, []).append((schema, message, decoded))
    return out


def check_mcap(path: Path, positions: Sequence[Position], frame_id: str = "map") -> None:
    topics = mcap_messages(path)
    bound = [p for p in positions if p.identity_bound]
    robots = sorted({p.robot for p in bound})
    assert sorted(topics) == sorted(f"/space/demo/{r}/pose" for r in robots)
    for robot in robots:
        expected = [p for p in bound if p.robot == robot]
        items = topics[f"/space/demo/{robot}/pose"]
        assert len(items) == len(expected)
        assert items[0][0].name == "geometry_msgs/msg/PoseWithCovarianceStamped"
        for (_, record, msg), pos in zip(items, expected, strict=True):
            assert stamp_ns(msg.header.stamp.sec, msg.header.stamp.nanosec) == pos.timestamp_ns
            assert record.log_time == pos.timestamp_ns
            assert msg.header.frame_id == frame_id
            p = msg.pose.pose.position
            assert (p.x, p.y, p.z) == pos.position_m
            np.testing.assert_array_equal(msg.pose.covariance, covariance_6x6(pos.covariance_m2))


def check_csv(path: Path, positions: Sequence[Position]) -> None:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == list(CSV_FIELDS)
    assert len(rows) == len(positions)
    for row, pos in zip(rows, positions, strict=True):
        assert int(row["timestamp_ns"]) == pos.timestamp_ns and row["robot"] == pos.robot
        xyz = tuple(float(row[k]) for k in ("x_m", "y_m", "z_m"))
        assert xyz == pos.position_m
        assert float(row["cov_yz_m2"]) == pos.covariance_m2[1][2]
        assert row["cameras"].split(";") == list(pos.cameras)
        assert row["identity_bound"] == str(int(pos.identity_bound))


def test_a_recordings_positions_read_back_from_mcap_and_csv_equal_it(tmp_path: Path) -> None:
    sent = [position("alpha", 1_800_000_000_000_000_000 + i * 40_000_000) for i in range(6)]
    sent += [position("track-2", 1_800_000_000_010_000_000)]
    sent += [position("bravo", 1_800_000_000_020_000_000 + i * 40_000_000) for i in range(3)]
    rrd = record(tmp_path, sent)
    out_mcap, out_csv = tmp_path / "out.mcap", tmp_path / "out.csv"
    assert cli_main(["export", str(rrd), "--mcap", str(out_mcap), "--csv", str(out_csv)]) == 0
    positions = recording_positions(rrd)
    assert len(positions) == len(sent)
    check_mcap(out_mcap, positions)
    check_csv(out_csv, positions)


@pytest.mark.slow
def test_the_demo_recording_exports_to_mcap_and_csv_equal_to_its_positions(
    tmp_path_factory: pytest.TempPathFactory, room_calibration, tmp_path: Path
) -> None:
    run = reference_run(tmp_path_factory, room_calibration.path.parent / "calibration")
    out_mcap, out_csv = tmp_path / "demo.mcap", tmp_path / "demo.csv"
    proc = subprocess.run(
        [sys.executable, "-m", "space.apps.cli", "export", str(run.rrd), "--mcap", str(out_mcap),
         "--csv", str(out_csv), "--frame-id", "room"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    positions = recording_positions(run.rrd)
    assert any(p.identity_bound for p in positions) and not all(p.identity_bound for p in positions)
    check_mcap(out_mcap, positions, frame_id="room")
    check_csv(out_csv, positions)


def test_a_recording_without_positions_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    rrd = record(tmp_path, [])
    assert cli_main(["export", str(rrd), "--csv", str(tmp_path / "x.csv")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"space export: {rrd}: the recording holds no robot positions"
    assert not (tmp_path / "x.csv").exists()


def test_mcap_without_rosbags_names_the_extra(
    tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    rrd = record(tmp_path, [position("alpha")])
    monkeypatch.setitem(sys.modules, "rosbags.typesys", None)
    assert cli_main(["export", str(rrd), "--mcap", str(tmp_path / "x.mcap")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install 'space[ros2]'" in err[0]
