"""The hall shipped with the package: 16 cameras, 12 robots; it loads, validates, every robot
is in view of two or more cameras all along its path, and the fusion bench runs on it."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from space.apps.bench import fusion as bench
from space.apps.bench.fusion_latency import decompose
from space.apps.bench.fusion_synthetic import room_path, synthetic_cameras
from space.config import EXAMPLE_ROOM, load_room
from space.fusion.identity import IdentityDecoder

HALL = room_path("hall")


def test_the_hall_loads_and_validates() -> None:
    room = load_room(HALL)
    assert HALL.parent == EXAMPLE_ROOM.parent and HALL.name == "hall.toml"
    assert room.size_m == (20.0, 15.0, 4.0)
    assert len(room.cameras) == 16 and len(room.robots) == 12
    assert len({c.source.seed for c in room.cameras}) == 16
    # The example room's scheme: current-level codes, the same two levels for every robot.
    example = load_room(EXAMPLE_ROOM).robots[0]
    assert {r.identity_levels_ma for r in room.robots} == {example.identity_levels_ma}
    codes = [r.identity_code for r in room.robots]
    assert len(set(codes)) == 12 and {len(c) for c in codes} == {len(example.identity_code)}
    for a, b in itertools.combinations(codes, 2):
        assert sum(x != y for x, y in zip(a, b, strict=True)) >= 4
    IdentityDecoder({r.id: r.identity_code for r in room.robots}, levels=True)
    ceiling = [c for c in room.cameras if c.source.position_m[2] > 3.85]
    assert len(ceiling) == 4


def test_every_robot_is_seen_by_two_cameras_along_its_path() -> None:
    room = load_room(HALL)
    cameras = synthetic_cameras(room)
    assert cameras is not None and len(cameras) == 16
    for robot in room.robots:
        times = np.linspace(0.0, 2 * robot.trajectory.period_s, 400)
        points = robot.position_m(times)
        seen = np.zeros(times.size, dtype=int)
        for camera in cameras.values():
            _, visible = camera.project(points)
            facing = (camera.centre_m - points) @ np.asarray(robot.ired_axis) > 0
            seen += visible & facing
        assert seen.min() >= 2, f"{robot.id} is seen by {seen.min()} camera(s) at times"


def test_the_example_rooms_synthetic_cameras_are_the_corner_cameras() -> None:
    from space.apps.bench.recorder import synthetic_room_cameras

    room = load_room(EXAMPLE_ROOM)
    ours, corners = synthetic_cameras(room), synthetic_room_cameras(room)
    for name, model in corners.items():
        assert np.allclose(ours[name].pose.R_cam_from_world, model.pose.R_cam_from_world)
        assert np.allclose(ours[name].centre_m, model.centre_m)
        assert ours[name].intrinsics.fx == model.intrinsics.fx


def test_the_decomposition_adds_up_to_the_latency() -> None:
    ms = 1_000_000
    # timestamp, callback, step, stepped, publish, done, gc  (wall ns)
    stages = np.array(
        [
            [1, 10 * ms, 11 * ms, 13 * ms, 13 * ms, 14 * ms, 0],
            [2, 14 * ms, 15 * ms, 16 * ms, 16 * ms, 17 * ms, ms // 2],
        ],
        dtype=np.int64,
    )
    # sent, first position put: the second was sent at 12 ms, while the first was fused.
    firsts = {1: (9 * ms, 13 * ms + ms // 10), 2: (12 * ms, 16 * ms + ms // 2)}
    out = decompose(stages, firsts)
    assert out["samples"] == 2
    parts = ("transit", "queued", "handoff", "decode", "fuse", "publish")
    # without the time the callback heard it: all of the wait is the node's
    assert out["queued"]["tail_mean_ms"] == pytest.approx(2.0)  # 12 -> 14 ms, the first's end
    assert out["transit"]["tail_mean_ms"] == pytest.approx(0.0)
    assert out["handoff"]["p50_ms"] == pytest.approx(0.5)  # the first's 9 -> 10 ms, 1 and 0
    assert sum(out[p]["tail_mean_ms"] for p in parts) == pytest.approx(out["total"]["tail_mean_ms"])
    assert out["gc"]["pauses"] == 1 and out["gc"]["tail_mean_ms"] == pytest.approx(0.5)
    assert decompose(np.zeros((0, 7), dtype=np.int64), {}) == {"samples": 0}

    # heard by the callback at 9.5 and 12.4 ms: the first's hop; the second's 0.4 ms hop
    # passed while the node fused the first, so all its 2 ms to the first's end are waiting
    heard = np.array([[9 * ms + ms // 2], [12 * ms + 4 * ms // 10]], dtype=np.int64)
    out = decompose(np.hstack([stages, heard]), firsts)
    assert out["transit"]["p50_ms"] == pytest.approx(0.25)  # the first's 0.5, 0
    assert out["queued"]["tail_mean_ms"] == pytest.approx(2.0)  # 12 -> 14 ms
    assert out["transit"]["tail_mean_ms"] == out["handoff"]["tail_mean_ms"] == 0.0
    assert out["handoff"]["p50_ms"] == pytest.approx(0.25)  # the first's 9.5 -> 10 ms, 0
    assert sum(out[p]["tail_mean_ms"] for p in parts) == pytest.approx(out["total"]["tail_mean_ms"])

    # the second heard at 14.2 ms, once the receiving thread had fused the first (in the
    # network till then), and fused at once: 2 ms waiting, 0.2 ms hop
    stages[1, 1:6] += ms // 5
    heard[1, 0] = 14 * ms + ms // 5
    out = decompose(np.hstack([stages, heard]), {**firsts, 2: (12 * ms, 16 * ms + 7 * ms // 10)})
    assert out["queued"]["tail_mean_ms"] == pytest.approx(2.0)
    assert out["transit"]["tail_mean_ms"] == pytest.approx(0.2)
    assert sum(out[p]["tail_mean_ms"] for p in parts) == pytest.approx(out["total"]["tail_mean_ms"])
    # busy 4 + 3 ms: over the rows' own 7.2 ms, or over a longer time the node ran
    assert out["busy_share"] == pytest.approx(7 / 7.2)
    assert decompose(np.hstack([stages, heard]), firsts, span_ns=70 * ms)["busy_share"] == (
        pytest.approx(0.1)
    )


@pytest.mark.slow
def test_the_fusion_bench_runs_in_the_hall(tmp_path: Path) -> None:
    result = bench.run_fusion_bench(
        HALL, duration_s=3.0, single_s=0.0, latency_s=2.0, real_s=0.0, repeats=1,
        workdir=tmp_path,
    )  # fmt: skip
    assert (result["room"], result["cameras"], result["robots"]) == ("hall", 16, 12)
    assert result["synthetic"]["multi_positions"] > 100
    latency = result["latency"]
    for leg in ("node", "relay"):
        assert latency[leg]["samples"] > 50 and latency[leg]["exit_code"] == 0
    stages = latency["node"]["stages"]
    assert stages["samples"] > 50
    for part in ("transit", "queued", "handoff", "decode", "fuse", "publish"):
        assert stages[part]["p50_ms"] >= 0
    text = bench.format_fusion_bench(result)
    assert "room hall (16 cameras, 12 robots)" in text and "where the node's time goes" in text


@pytest.mark.slow
def test_the_tracker_reads_level_spots_before_new_tracks_renumber_its_rows(tmp_path: Path) -> None:
    # Ten seconds of the hall's traffic: half a second in, a bracket both takes level spots
    # for its tracks and prunes a duplicate; the rows were once read after the pruning.
    from space.apps.bench.fusion_synthetic import synthetic_observations, synthetic_room
    from space.fusion.step import FusionStep, camera_models, spots_of
    from space.fusion.tracker import Tracker

    room = synthetic_room(load_room(HALL), tmp_path)
    cameras = camera_models(room)
    traffic = synthetic_observations(room, cameras, 10.0, 2024)[:400]
    step = FusionStep(room, cameras)
    tracker = Tracker(cameras, step.engine.tracker.config)
    for _, obs in traffic:
        tracker.update(obs.camera, obs.timestamp_ns, spots_of(obs, step.levels_ma))
    assert len(tracker.estimates()) >= 10


def test_legs_in_turns_are_pooled_and_each_turn_is_kept() -> None:
    from space.apps.bench.fusion_latency import _pooled, _Turn, turn_count

    assert (turn_count(20, 4), turn_count(10, 4), turn_count(2, 4), turn_count(20, 0)) == (
        4, 2, 1, 1,
    )  # fmt: skip
    ms = 1e-3
    first = _Turn([1 * ms, 2 * ms], [2 * ms, 3 * ms], 0, 0, 3, {}, {"late": 1}, None)
    second = _Turn([3 * ms], [4 * ms], 1, -15, 2, {}, {"late": 2, "overload": 1}, None)
    out = _pooled([first, second])
    assert out["samples"] == 3 and out["max_ms"] == pytest.approx(3.0)
    assert out["p50_ms"] == pytest.approx(2.0) and out["received"]["samples"] == 3
    assert (out["published"], out["unstamped"], out["exit_code"]) == (5, 1, -15)
    assert out["dropped"] == {"late": 3, "overload": 1}
    assert "stages" not in out
    assert out["cpu"] is None  # no CPU times: nothing said of the machine

    # CPU times (user nice system idle iowait irq softirq steal) around each turn
    first.cpu = ((0,) * 8, (10, 0, 10, 30, 0, 0, 0, 50))
    second.cpu = ((0,) * 8, (30, 0, 0, 70, 0, 0, 0, 0))
    cpu = _pooled([first, second])["cpu"]
    assert cpu == pytest.approx({"steal": 0.25, "idle": 0.5, "busy": 0.25})


def test_the_machine_s_cpu_times_are_read_from_the_kernel_s_counters(tmp_path: Path) -> None:
    from space.apps.bench.cpu_times import cpu_shares, cpu_times

    stat = tmp_path / "stat"
    stat.write_text("cpu  100 5 50 800 10 0 5 30 0 0\ncpu0 50 2 25 400 5 0 2 15 0 0\n")
    assert cpu_times(stat) == (100, 5, 50, 800, 10, 0, 5, 30)
    later = (200, 5, 70, 1000, 10, 0, 5, 130)  # 100 user, 20 system, 200 idle, 100 steal
    assert cpu_shares([(cpu_times(stat), later)]) == pytest.approx(
        {"steal": 100 / 420, "idle": 200 / 420, "busy": 120 / 420}
    )
    for text in ("", "intr 1 2 3\n", "cpu  1 2 x 4 5 6 7 8\n", "cpu  1 2 3\n"):
        stat.write_text(text)
        assert cpu_times(stat) is None, text
    assert cpu_times(tmp_path / "absent") is None
    assert cpu_shares([(None, later)]) is None and cpu_shares([]) is None
    now = cpu_times()  # this machine's, where it has them
    assert now is None or (len(now) == 8 and all(v >= 0 for v in now))
