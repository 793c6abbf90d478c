"""``space demo``: the summary's arithmetic, the derived room, and the whole room run as
separate processes (figures against truth, the recording, Ctrl-C, a node that fails, bad
options)."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from demo_support import (
    MARKER,
    ROOT,
    demo_command,
    leftovers,
    marked_env,
    observations_of,
    realtime_permitted,
    reference_run,
    without_realtime,
)

from space.apps.demo import end_of_run_ns, truth_payload
from space.apps.demo_room import (
    calibration_folder,
    calibration_key,
    demo_room,
    ensure_calibration,
    is_calibrated,
)
from space.apps.demo_summary import coverage, format_summary, latency_ms, summarise
from space.config import EXAMPLE_ROOM, load_room
from space.errors import ConfigError
from space.messages import Position, Truth, decode
from space.viz import read_config, rerun_cli

T0 = 1_800_000_000 * 10**9


@pytest.fixture(scope="module")
def example():
    return load_room(EXAMPLE_ROOM)


# ----------------------------------------------------------------------------- summary


def _position(robot, t_ns, xyz, cameras=("cam0", "cam1"), track=1, bound=True) -> Position:
    return Position(
        room="demo", robot=robot if bound else f"track-{track}", track=track, timestamp_ns=t_ns,
        position_m=tuple(xyz), covariance_m2=((1e-6, 0, 0), (0, 1e-6, 0), (0, 0, 1e-6)),
        velocity_m_s=(0.0, 0.0, 0.0), cameras=cameras, identity_bound=bound,
    )  # fmt: skip


def test_errors_coverage_identity_and_latency_are_measured_against_the_trajectory(example):
    alpha, bravo = example.robots[:2]
    step = 100_000_000
    positions = []
    arrivals = {}
    for k in range(20):  # 2 s: a track, bound from 0.5 s, seen by 2 cameras then by 1
        t = T0 + k * step
        offset = np.array([0.003, 0.0, 0.004]) if k < 14 else np.array([0.0, 0.02, 0.0])
        cams = ("cam0", "cam1") if k < 14 else ("cam0",)
        arrivals[t] = t + 1_000_000
        positions.append(
            (
                t + 3_000_000,
                _position("alpha", t, alpha.position_m(t * 1e-9) + offset, cams, bound=k >= 5),
            )
        )
    far = bravo.position_m(T0 * 1e-9 + 1.95)  # a swap: "alpha" where bravo is
    positions.append((0, _position("alpha", T0 + 1_950_000_000, far, ("cam0",))))
    summary = summarise(
        [alpha, bravo], positions, arrivals, {"cam0": 20, "cam1": 14}, T0, T0 + 2 * 10**9,
        wall_s=4.0, rrd="x.rrd", scheduling={"router": "SCHED_FIFO 10", "cameras": "normal"},
    )  # fmt: skip
    a, b = summary.robots["alpha"], summary.robots["bravo"]
    assert a.multi.samples == 9 and a.multi.rmse_m == pytest.approx(0.005)
    assert a.multi.p95_m == pytest.approx(0.005)
    assert a.single.samples == 7 and a.misidentified == 1
    assert a.single.rmse_m > 0.02  # the swap counts against it
    assert a.bound_after_s == pytest.approx(0.5)
    # The unbound start belongs to the same track: seen by 2 cameras for 14 of 20 slices.
    assert a.seen_multi_share == pytest.approx(0.7)
    assert a.seen_single_share == pytest.approx(0.3)
    assert b.multi.samples == 0 and b.bound_after_s is None and math.isnan(b.multi.rmse_m)
    assert summary.latency_samples == 20 and summary.latency_p50_ms == pytest.approx(2.0)
    assert summary.simulated_s == pytest.approx(2.0) and summary.unbound_positions == 5
    data = summary.to_json()
    assert set(data["robots"]) == {"alpha", "bravo"} and data["rrd"] == "x.rrd"
    assert data["robots"]["alpha"]["samples"] == 9 and data["robots"]["bravo"]["rmse_m"] is None
    json.dumps(data, allow_nan=False)
    table = format_summary(summary)
    assert "alpha" in table and "5.0" in table and "never bound" in table and "rerun x.rrd" in table
    assert "\nscheduling: router SCHED_FIFO 10, cameras normal\n" in table
    assert data["scheduling"] == {"router": "SCHED_FIFO 10", "cameras": "normal"}


def test_coverage_counts_each_slice_by_its_best_position() -> None:
    stamps = np.array([0, 50, 150, 350]) * 1_000_000
    cams = np.array([1, 2, 1, 1])
    assert coverage(stamps, cams, 0, 400_000_000, 0.1) == (0.25, 0.5)
    assert latency_ms({5: 1_000_000}, [(0, 5, 3_000_000), (0, 6, 9)]).tolist() == [2.0]


def test_latency_times_each_track_by_the_position_that_answered_the_observation() -> None:
    heard = {5: 1_000_000, 7: 2_000_000}
    positions = [
        (0, 5, 3_000_000),  # track 0 on the observation stamped 5
        (1, 5, 4_000_000),  # track 1 on the same observation
        (0, 7, 5_000_000),  # track 0 on the observation stamped 7
        (1, 5, 60_000_000),  # track 1 on a later, older frame: its time stayed 5, left out
    ]
    assert latency_ms(heard, positions).tolist() == [2.0, 3.0, 3.0]


def test_truth_messages_carry_every_robot_where_its_trajectory_says(example) -> None:
    stamp = T0 + 123
    truth = decode(truth_payload(example, stamp), Truth)
    robots = truth.positions_m()
    assert truth.timestamp_ns == stamp and set(robots) == set(example.robot_ids)
    np.testing.assert_allclose(robots["bravo"], example.robot("bravo").position_m(stamp * 1e-9))


# ----------------------------------------------------------------------------- the room


def test_the_demo_room_takes_the_first_cameras_and_robots_and_moves_the_noise_seeds(
    example, tmp_path: Path
) -> None:
    room = demo_room(example, endpoint="tcp/127.0.0.1:7999", calibration_dir=tmp_path,
                     cameras=2, robots=1, seed=3)  # fmt: skip
    assert room.camera_ids == ("cam0", "cam1") and room.robot_ids == ("alpha",)
    assert [c.source.seed for c in room.cameras] == [3101, 3102]
    assert room.cameras[1].calibration == tmp_path / "cam1.toml"
    assert room.zenoh.mode == "client" and room.zenoh.connect == ("tcp/127.0.0.1:7999",)
    assert room.router.listen == ("tcp/127.0.0.1:7999",) and not room.zenoh.multicast_scouting
    # Calibration depends on what the cameras are and where they stand, not on their noise.
    again = demo_room(example, endpoint="tcp/127.0.0.1:1", calibration_dir=tmp_path,
                      cameras=2, seed=0)  # fmt: skip
    assert calibration_key(room) == calibration_key(again)
    moved = dataclasses.replace(
        again.cameras[0], source=dataclasses.replace(again.cameras[0].source, look_at_m=(3, 2, 0))
    )
    assert calibration_key(dataclasses.replace(again, cameras=(moved, again.cameras[1]))) != (
        calibration_key(again)
    )
    for bad, match in (({"cameras": 5}, "--cameras 5"), ({"robots": 0}, "--robots 0"),
                       ({"seed": -1}, "--seed -1")):  # fmt: skip
        with pytest.raises(ConfigError, match=match):
            demo_room(example, endpoint="tcp/127.0.0.1:1", calibration_dir=tmp_path, **bad)


@pytest.mark.slow
def test_a_cached_calibration_is_used_as_it_is_and_an_incomplete_one_is_not(
    example, room_calibration, tmp_path: Path
) -> None:
    room = demo_room(example, endpoint="tcp/127.0.0.1:1", calibration_dir=tmp_path, cameras=2)
    folder = calibration_folder(room, tmp_path)
    folder.mkdir(parents=True)
    source = room_calibration.path.parent / "calibration"
    shutil.copy(source / "cam0.toml", folder)
    assert not is_calibrated(room, folder)
    shutil.copy(source / "cam1.toml", folder)
    stamp = (folder / "cam1.toml").stat().st_mtime_ns
    assert ensure_calibration(room, tmp_path) == folder  # no calibration run: it is there
    assert (folder / "cam1.toml").stat().st_mtime_ns == stamp
    assert folder.parent == tmp_path / "demo-calibration"


def test_the_run_ends_just_before_a_bracket_starts(example) -> None:
    end = end_of_run_ns(example, T0, 3.5)
    assert end == T0 + 35 * 100_000_000 - 1  # 10 brackets/s: 100 ms each


# ----------------------------------------------------------------------------- processes


@pytest.mark.slow
def test_demo_runs_the_room_to_its_summary_and_recording(
    room_calibration, tmp_path_factory: pytest.TempPathFactory
) -> None:
    run = reference_run(tmp_path_factory, room_calibration.path.parent / "calibration")
    assert run.returncode == 0, run.stderr[-3000:]
    assert "Traceback" not in run.stderr
    summary = run.summary
    alpha = summary["robots"]["alpha"]
    assert alpha["identity_bound"] and alpha["samples"] >= 10
    # Far below what a timing or calibration fault gives (decimetres to metres). The fusion
    # publishes after each camera's bracket; which camera of an instant comes first varies
    # from run to run, and so do the figures, hence the median as well.
    truth = load_room(EXAMPLE_ROOM).robot("alpha")
    errors = [
        math.dist(p["position_m"], truth.position_m(p["timestamp_ns"] * 1e-9))
        for p in run.position_messages() if p["identity_bound"]
    ]  # fmt: skip
    assert np.median(errors) < 0.01 and alpha["rmse_m"] < 0.05
    assert alpha["misidentified"] == 0 and alpha["seen_multi_share"] > 0.4
    assert summary["simulated_s"] == pytest.approx(3.5, abs=1e-6)
    assert 0 < summary["latency_p99_ms"] < 1000
    assert summary["observations"]["cam0"] >= 30 and summary["notes"] == []
    assert "room time" in run.stderr  # the progress display
    done = subprocess.run([*rerun_cli(), "rrd", "verify", str(run.rrd)], capture_output=True)
    assert done.returncode == 0, done.stderr
    assert {"room.toml", "calibration/cam0.toml"} <= set(read_config(run.rrd))
    entities = _entities(run.rrd)
    for entity in ("/world/room", "/world/cameras/cam1", "/world/robots/alpha/trail",
                   "/world/truth/alpha/position", "/plots/error_mm/alpha"):  # fmt: skip
        assert entity in entities
    # What the demo heard is in the recording, but for the brackets in flight when the nodes
    # stopped: a camera's last one (its frames, each a message) may reach the demo's listener
    # and not the recorder, or the other way round.
    observations = observations_of(run.rrd)
    assert all(o.get("frame_index") is not None for o in observations.values())  # per frame
    frames = max(o["frame_count"] for o in observations.values())
    heard = sum(summary["observations"].values())
    assert abs(len(observations) - heard) <= frames * len(summary["observations"]), (
        len(observations),
        heard,
    )
    assert len(run.position_messages()) == summary["positions"]


ZENOH_THREAD = re.compile(r"(app|net|acc|rx|tx)-\d+")


@pytest.mark.slow
def test_the_router_fusion_node_and_listener_run_under_sched_fifo_and_the_cameras_do_not(
    room_calibration, tmp_path_factory: pytest.TempPathFactory
) -> None:
    if not realtime_permitted():
        pytest.skip("SCHED_FIFO is not permitted here")
    run = reference_run(tmp_path_factory, room_calibration.path.parent / "calibration")
    assert run.returncode == 0, run.stderr[-3000:]
    assert run.summary["scheduling"] == {
        "router": "SCHED_FIFO 10", "fusion node": "SCHED_FIFO 10", "listener": "SCHED_FIFO 10",
        "cameras": "normal", "recorder": "normal",
    }  # fmt: skip
    fifo = (os.SCHED_FIFO, 10)
    roles = {"space.nodes.router": "router", "simtime fusion": "fusion", "simtime camera": "camera",
             "simtime record": "recorder", "space.apps.demo": "demo"}  # fmt: skip
    seen: dict[str, int] = {}
    assert run.threads, "nothing to check"
    for pid, proc in run.threads.items():
        role = next((r for text, r in roles.items() if text in proc.cmdline), None)
        if role is None:
            continue
        seen[role] = seen.get(role, 0) + 1
        zenoh = [t for t in proc.threads.values() if ZENOH_THREAD.fullmatch(t[0])]
        main = proc.threads[pid][1:]
        if role in ("router", "fusion", "demo"):
            # The Zenoh session's threads (which run the callbacks) inherited SCHED_FIFO.
            assert len(zenoh) >= 4 and {t[1:] for t in zenoh} == {fifo}, (role, proc)
            # The demo asks for it only while it opens its session: its main thread, and so
            # the cameras and the recorder it starts, stay at normal priority.
            assert main == ((os.SCHED_OTHER, 0) if role == "demo" else fifo), (role, proc)
        else:  # (the recorder's Rerun SDK runs a watchdog thread of its own at FIFO 1)
            assert main == (os.SCHED_OTHER, 0), (role, proc)
            assert fifo not in {t[1:] for t in proc.threads.values()}, (role, proc)
    assert seen == {"router": 1, "fusion": 1, "camera": 2, "recorder": 1, "demo": 1}, seen


def _entities(rrd: Path) -> set[str]:
    from rerun.chunk import RrdReader

    return {str(chunk.entity_path) for chunk in RrdReader(rrd).stream()}


def _pid_of(marker: str, text: str) -> int:
    needle = f"{MARKER}={marker}".encode()
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit() and needle in (proc / "environ").read_bytes().split(b"\0"):
                if text in (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode():
                    return int(proc.name)
        except OSError:
            continue
    raise AssertionError(f"no process {text!r}")


def _grown(path: Path, size: int, demo: subprocess.Popen, timeout_s: float = 120) -> int:
    deadline = time.monotonic() + timeout_s
    while not (path.is_file() and path.stat().st_size > size):
        assert demo.poll() is None, demo.communicate()
        assert time.monotonic() < deadline, f"{path} did not grow within {timeout_s} s"
        time.sleep(0.2)
    return path.stat().st_size


@pytest.mark.slow
def test_a_camera_that_dies_is_left_out_and_ctrl_c_stops_every_node_with_summary_and_recording(
    room_calibration, tmp_path: Path
) -> None:
    env, marker = marked_env()
    calibration = room_calibration.path.parent / "calibration"
    # Run where SCHED_FIFO is not permitted: the demo says so once and runs all the same.
    launcher = without_realtime()
    cmd = [*(launcher or ()), *demo_command(calibration, tmp_path, "--seconds", "600")]
    demo = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    positions = tmp_path / "positions.jsonl"
    try:
        size = _grown(positions, 0, demo)
        os.kill(_pid_of(marker, "--camera cam1"), signal.SIGKILL)  # its host goes down
        time.sleep(1.0)
        _grown(positions, positions.stat().st_size, demo)  # the room goes on without it
        demo.send_signal(signal.SIGINT)
        out, err = demo.communicate(timeout=90)
    finally:
        if demo.poll() is None:
            demo.kill()
            demo.communicate()
    assert size > 0 and demo.returncode == 130, err[-3000:]
    summary = json.loads(out)
    failed = [n for n in summary["notes"] if n.startswith("camera cam1 stopped")]
    assert len(failed) == 1 and "exit status -9" in failed[0], summary["notes"]
    assert any(n.startswith("interrupted") for n in summary["notes"])
    if launcher is not None:
        warned = [line for line in err.splitlines() if "SCHED_FIFO" in line]
        assert len(warned) == 1 and "cannot use SCHED_FIFO priority 10" in warned[0], err
        assert set(summary["scheduling"].values()) == {"normal"}, summary["scheduling"]
    assert summary["observations"]["cam0"] > summary["observations"]["cam1"] > 0
    assert summary["positions"] == len(positions.read_text().splitlines())
    logs = "".join(p.read_text() for p in (tmp_path / "logs").iterdir())
    assert "Traceback" not in err and "Traceback" not in logs
    assert not leftovers(marker)
    done = subprocess.run([*rerun_cli(), "rrd", "verify", str(tmp_path / "demo.rrd")],
                          capture_output=True)  # fmt: skip
    assert done.returncode == 0, done.stderr  # finalised: footers present


def _demo(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "space.apps.demo", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=120)  # fmt: skip


@pytest.mark.slow
def test_a_config_with_a_typo_and_impossible_options_get_one_line_each(tmp_path: Path) -> None:
    bad = tmp_path / "room.toml"
    bad.write_text(EXAMPLE_ROOM.read_text().replace("rate_hz", "rate_hx", 1))
    done = _demo("--config", str(bad))
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "cameras[0].bracket.rate_hx" in lines[0]
    assert "did you mean 'rate_hz'" in lines[0]
    for args, text in ((["--cameras", "7"], "--cameras 7"), (["--seconds", "0"], "--seconds"),
                       (["--exec-prefix", "cam0"], "ROLE=COMMAND")):  # fmt: skip
        done = _demo(*args, "--calibration-dir", str(tmp_path))
        assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
        assert text in done.stderr and "Traceback" not in done.stderr


@pytest.mark.slow
def test_a_router_port_in_use_is_named_and_nothing_is_left_running(
    room_calibration, tmp_path: Path
) -> None:
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        env, marker = marked_env()
        cmd = demo_command(room_calibration.path.parent / "calibration", tmp_path,
                           "--router-listen", f"tcp/127.0.0.1:{port}")  # fmt: skip
        done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert lines[-1].startswith("space demo: the router did not start")
    assert "Address already in use" in lines[-1] and "Traceback" not in done.stderr
    assert not leftovers(marker)


@pytest.mark.slow
def test_a_camera_id_the_room_does_not_have_is_one_line() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "space.nodes.simtime", "camera", "--config", str(EXAMPLE_ROOM),
         "--camera", "cam9", "--start-ns", "0"],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert "no camera 'cam9' (known: cam0, cam1, cam2, cam3)" in done.stderr
