"""The fusion bench's capture -> position received: each camera's messages are published after
their frame's readout and the camera step's time, one at a time per camera; the latency's parts
add up to it; and real messages through a fusion node process come back split into those parts."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from space.apps.bench import fusion as bench
from space.apps.bench.fusion_received import PARTS, Scheduled, run_received, schedule, split
from space.apps.bench.fusion_rendered import Timed
from space.apps.bench.fusion_scoring import Frame
from space.config import load_room
from space.errors import SpaceError
from space.fusion.step import camera_models
from space.messages import Observation, Position

MS = 1_000_000


def _obs(camera: str, timestamp_ns: int) -> Observation:
    return Observation(
        room="demo", camera=camera, sequence=1, timestamp_ns=timestamp_ns,
        reference_exposure_s=0.002, exposures_s=(0.009,), adapted=False, spots=(),
    )  # fmt: skip


def _timed(camera: str, capture_ms: int, ready_ms: int, wall_ms: int, cpu_ms: int) -> Timed:
    frame = Frame(_obs(camera, capture_ms * MS), {})
    return Timed(frame, ready_ms * MS, wall_ms * MS, 0, cpu_ms * MS)


def test_a_camera_publishes_after_the_readout_and_its_previous_step() -> None:
    cam0 = [_timed("cam0", 5, 15, 30, 3), _timed("cam0", 25, 35, 2, 1)]
    cam1 = [_timed("cam1", 8, 20, 1, 1)]
    cpu = schedule([cam0, cam1], "demo")
    assert [(s.obs.camera, s.due_ns // MS) for s in cpu] == [("cam0", 18), ("cam1", 21),
                                                              ("cam0", 36)]  # fmt: skip
    assert cpu[0].key == "space/demo/cameras/cam0/observations"
    wall = schedule([cam0, cam1], "demo", step_time="wall")
    # cam0's first step takes 30 ms of wall time: its second message waits for it.
    assert [(s.obs.camera, s.due_ns // MS) for s in wall] == [("cam1", 21), ("cam0", 45),
                                                               ("cam0", 47)]  # fmt: skip
    assert wall[2].step_ns == 2 * MS and wall[2].due_ns - wall[2].ready_ns == 12 * MS
    with pytest.raises(SpaceError, match="cpu or wall"):
        schedule([cam0], "demo", step_time="gpu")


def _position(timestamp_ns: int) -> Position:
    eye = ((1e-6, 0.0, 0.0), (0.0, 1e-6, 0.0), (0.0, 0.0, 1e-6))
    return Position(
        room="demo", robot="alpha", track=1, timestamp_ns=timestamp_ns,
        position_m=(1.0, 2.0, 0.3), covariance_m2=eye, velocity_m_s=(0.0, 0.0, 0.0),
        cameras=("cam0",), identity_bound=True,
    )  # fmt: skip


def test_the_parts_add_up_to_capture_to_received() -> None:
    shift = 1_000 * MS
    scheduled = [
        Scheduled("k", _obs("cam0", 100 * MS), 115 * MS, 2 * MS, 119 * MS),  # waited 2 ms
        Scheduled("k", _obs("cam1", 300 * MS), 312 * MS, 1 * MS, 313 * MS),
    ]
    sent = [shift + 119 * MS + MS // 2, shift + 313 * MS]
    positions = [
        (_position(shift + 100 * MS), shift + 124 * MS, shift + 123 * MS),
        (_position(shift + 300 * MS), shift + 316 * MS, shift + 315 * MS),
        (_position(shift + 301 * MS), shift + 317 * MS, shift + 316 * MS),  # no such message
        (_position(shift + 50 * MS), shift + 70 * MS, shift + 69 * MS),  # in the warm-up
    ]
    out = split(scheduled, sent, shift, positions, warm_ns=90 * MS)
    assert out["positions"] == 3 and out["unsplit"] == 1
    assert out["received"]["max_ms"] == pytest.approx(24.0)
    parts = out["parts"]
    assert [name for name, _ in PARTS] + ["total"] == list(parts)
    top = {name: parts[name]["tail_mean_ms"] for name in parts}  # the 24 ms one
    assert top["sensor"] == pytest.approx(15.0) and top["camera_step"] == pytest.approx(2.0)
    assert top["camera_queue"] == pytest.approx(2.0)
    assert top["publisher_late"] == pytest.approx(0.5)
    assert top["node"] == pytest.approx(3.5) and top["delivery"] == pytest.approx(1.0)
    assert sum(top[name] for name, _ in PARTS) == pytest.approx(top["total"])
    assert top["total"] == pytest.approx(24.0)


@pytest.mark.slow
def test_messages_through_a_fusion_node_come_back_split_into_their_parts(
    tmp_path: Path,
) -> None:
    room = bench.synthetic_room(load_room(bench.EXAMPLE_ROOM), tmp_path)
    traffic = bench.synthetic_observations(room, camera_models(room), 3.0, seed=5)
    per_camera: dict[str, list[Timed]] = {}
    for _, obs in traffic:
        ready_ns = obs.timestamp_ns + 12 * MS
        timed = Timed(Frame(obs, {}), ready_ns, 3 * MS, 0, 2 * MS)
        per_camera.setdefault(obs.camera, []).append(timed)
    out = run_received(
        room, tmp_path, {"frame": list(per_camera.values())}, duration_s=3.0, warmup_s=0.5
    )
    frame = out["frame"]
    assert frame["exit_code"] == 0 and frame["published_messages"] > 100
    assert frame["positions"] > 100 and frame["unsplit"] < frame["positions"]
    parts = frame["parts"]
    assert parts["sensor"]["p50_ms"] == pytest.approx(12.0)
    assert parts["camera_step"]["p99_ms"] == pytest.approx(2.0)
    # Nothing arrives before its frame is read out and the step is done.
    assert frame["received"]["p50_ms"] >= 14.0
    assert parts["node"]["p50_ms"] > 0 and parts["delivery"]["p50_ms"] > 0
    assert frame["node_stages"]["samples"] > 50


def test_the_bench_prints_both_pipelines_beside_each_other() -> None:
    scheduled = [Scheduled("k", _obs("cam0", 100 * MS), 115 * MS, 2 * MS, 117 * MS)]
    figures = split(scheduled, [117 * MS], 0, [(_position(100 * MS), 121 * MS, 120 * MS)], 0)
    received = {"step_time": "cpu", "scheduling": "normal", "frame": figures, "bracket": figures}
    lines = bench.received_lines(received)
    assert any(line.split()[:4] == ["capture", "->", "received", "p50"] for line in lines)
    assert any("21.0 / 21.0 ms" in line for line in lines)
    assert bench.received_lines({"step_time": "cpu", "frame": figures}) == []
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    args = parser.parse_args(["--received-s", "0", "--step-time", "wall"])
    assert args.received_s == 0 and args.step_time == "wall"
    assert parser.parse_args([]).received_s > 0 and parser.parse_args([]).step_time == "cpu"
