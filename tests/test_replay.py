"""Replay: fusion re-run offline from a recording's observations reproduces the recorded
positions; other parameters give other results; observations put back on Zenoh keep their
recorded timing."""

from __future__ import annotations

import argparse
import dataclasses
import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from space.apps.bench.recorder import publish_session, write_synthetic_room
from space.apps.replay import (
    ReplayError,
    add_arguments,
    code_period_ns,
    publish_recording,
    replay_offline,
    restamp_shift_ns,
    run,
)
from space.config import ZenohSettings, dump_room, load_room
from space.fusion.step import FusionStep, camera_models
from space.messages import Observation, Position, decode, encode, observations_key
from space.messages import Spot as MessageSpot
from space.nodes.recorder import main as recorder_main
from space.processes import free_port
from space.transport import LocalBus, open_transport
from space.viz import Recording, RoomLogger, Sinks, read_raw, scene_from_room

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "deploy" / "room.example.toml"


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> dict:
    folder = tmp_path_factory.mktemp("replay")
    room = write_synthetic_room(load_room(EXAMPLE), folder)
    bus = LocalBus()
    rrd = folder / "session.rrd"
    stop, ready = threading.Event(), threading.Event()
    thread = threading.Thread(
        target=recorder_main,
        args=(room, bus, Sinks(rrd=rrd, flush_s=0.2)),
        kwargs={"stop_event": stop, "on_ready": lambda r: ready.set()},
    )
    thread.start()
    assert ready.wait(20)
    published: list[Position] = []
    bus.subscribe("space/demo/robots/*/position", lambda k, p: published.append(decode(p)))
    publish_session(room, bus, duration_s=5.0, seed=11)
    stop.set()
    thread.join(60)
    return {"room": room, "rrd": rrd, "published": published, "folder": folder}


def replay_json(capsys: pytest.CaptureFixture, *argv: str) -> dict:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert run(parser.parse_args(list(argv))) == 0
    return json.loads(capsys.readouterr().out)


def test_offline_replay_reproduces_the_published_positions_within_1_mm(
    session: dict, capsys: pytest.CaptureFixture
) -> None:
    # No --config: the recording's own room configuration and calibration files are used.
    result = replay_json(capsys, str(session["rrd"]), "--json")
    robots = {r["robot"]: r for r in result["robots"]}
    published = session["published"]
    assert {"alpha", "bravo", "charlie"} <= set(robots)
    assert sum(r["recorded"] for r in robots.values()) == len(published)
    for r in robots.values():
        assert r["matched"] == r["recorded"] == r["positions"] > 0
        assert r["max_diff_m"] < 1e-3
    last = {p.robot: p for p in published}
    assert robots, "nothing to check"
    for name, r in robots.items():
        np.testing.assert_allclose(r["last_position_m"], last[name].position_m, atol=1e-3)
        assert r["last_timestamp_ns"] == last[name].timestamp_ns


def test_replay_with_other_parameters_gives_other_positions(
    session: dict, capsys: pytest.CaptureFixture
) -> None:
    room = session["room"]
    slower = dataclasses.replace(
        room, fusion=dataclasses.replace(room.fusion, confirm_updates=12, process_noise_m_s2=2.0)
    )
    config = dump_room(slower, session["folder"] / "slower.toml")
    result = replay_json(capsys, str(session["rrd"]), "--json", "--config", str(config))
    robots = {r["robot"]: r for r in result["robots"]}
    assert sum(r["positions"] for r in robots.values()) < len(session["published"])
    assert max(r["max_diff_m"] or 0.0 for r in robots.values()) > 1e-5


def test_replay_needs_observations(session: dict) -> None:
    room = session["room"]
    step = FusionStep(room, camera_models(room))
    positions_only = [m for m in read_raw(session["rrd"]) if m.key.endswith("/position")]
    with pytest.raises(ReplayError, match="no observations"):
        replay_offline(positions_only, step)


# ----------------------------------------------------------------------------- onto Zenoh


def timed_recording(room, path: Path, gaps_s: list[float], start_ns: int = 5 * 10**9) -> list:
    """A recording of observations that arrived ``gaps_s`` apart (recorder clock), the first
    captured at ``start_ns``."""
    recording = Recording(scene_from_room(room), Sinks(rrd=path))
    logger = RoomLogger(recording.stream, scene_from_room(room))
    spot = MessageSpot(640.0, 512.0, 0.1, (0.0, 0.0, 1.0), 0.1, 1.0, 0.0, 3.0, 0.01, 5.0)
    received = 1_000_000_000
    for i, gap in enumerate([0.0, *gaps_s]):
        received += round(gap * 1e9)
        obs = Observation(
            room.room, "cam0", i, start_ns + i * 40_000_000, 0.002, (0.009,), False, (spot,)
        )
        logger.handle(observations_key(room.room, "cam0"), encode(obs), received)
    logger.flush()
    recording.close()
    return read_raw(path)


def test_publish_puts_observations_on_zenoh_with_their_recorded_timing(tmp_path: Path) -> None:
    room = load_room(EXAMPLE)
    rng = np.random.default_rng(3)
    gaps = list(rng.choice([0.0, 0.02, 0.06, 0.15], size=24))
    messages = timed_recording(room, tmp_path / "timed.rrd", gaps)
    recorded = np.array([m.received_ns for m in messages]) / 1e9
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    arrivals: list[tuple[float, bytes]] = []
    with (
        open_transport(ZenohSettings(listen=(endpoint,))) as publisher,
        open_transport(ZenohSettings(connect=(endpoint,))) as subscriber,
    ):
        subscriber.subscribe(
            "space/demo/cameras/*/observations",
            lambda k, p: arrivals.append((time.monotonic(), p)),
        )
        # The transport's own publisher, which the replay then uses, must know the subscriber
        # (a separate probe's match says nothing of it: its first puts could still be dropped).
        assert publisher.wait_for_subscribers("space/demo/cameras/cam0/observations", 10)
        speed = 2.0
        done = publish_recording(
            messages, publisher, speed=speed, restamp_period_ns=code_period_ns(room)
        )
        deadline = time.monotonic() + 5
        while len(arrivals) < len(messages) and time.monotonic() < deadline:
            time.sleep(0.02)
    assert done.published == len(messages)
    # Observations go out best-effort (congestion control DROP, for latency): on a busy machine
    # Zenoh may drop one now and then, so the arrivals are matched to the recording by sequence.
    assert len(arrivals) >= len(messages) - 3, f"{len(arrivals)} of {len(messages)} arrived"
    sequence = [decode(m.payload).sequence for m in messages]
    arrived = {decode(payload).sequence: (t, payload) for t, payload in arrivals}
    first = min(arrived)
    wanted = (recorded - recorded[sequence.index(first)]) / speed
    kept = [i for i, seq in enumerate(sequence) if seq in arrived]
    got = np.array([arrived[sequence[i]][0] for i in kept]) - arrived[first][0]
    assert got[-1] == pytest.approx(wanted[kept[-1]], rel=0.15)
    np.testing.assert_allclose(got, wanted[kept], atol=0.05)
    # Restamped onto the current clock by whole identity-code periods.
    shift = done.shift_ns
    assert shift > 0 and shift % code_period_ns(room) == 0
    assert kept, "nothing to check"
    for i in kept:
        payload = arrived[sequence[i]][1]
        assert decode(payload).timestamp_ns == messages[i].timestamp_ns + shift
    assert abs(time.time_ns() - (messages[0].timestamp_ns + shift)) < 60 * 10**9


def test_publish_keeps_the_recorded_bytes_unless_asked_to_restamp(tmp_path: Path) -> None:
    room = load_room(EXAMPLE)
    messages = timed_recording(room, tmp_path / "keep.rrd", [0.001, 0.001])
    bus = LocalBus()
    got: list[bytes] = []
    bus.subscribe("space/demo/**", lambda k, p: got.append(p))
    done = publish_recording(messages, bus, speed=10.0)
    assert done.shift_ns == 0 and got == [m.payload for m in messages]
    with pytest.raises(ReplayError, match="speed"):
        publish_recording(messages, bus, speed=0.0)


def test_replaying_a_recording_without_calibration_files_says_what_to_give(
    tmp_path: Path,
) -> None:
    room = load_room(EXAMPLE)  # its calibration files do not exist
    rrd = tmp_path / "uncalibrated.rrd"
    recording = Recording(scene_from_room(room), Sinks(rrd=rrd))
    logger = RoomLogger(recording.stream, scene_from_room(room))
    logger.log_config(room)
    spot = MessageSpot(640.0, 512.0, 0.1, (0.0, 0.0, 1.0), 0.1, 1.0, 0.0, 3.0, 0.01, 5.0)
    obs = Observation("demo", "cam0", 0, 10**9, 0.002, (0.009,), False, (spot,))
    logger.handle(observations_key("demo", "cam0"), encode(obs), 1)
    logger.flush()
    recording.close()
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    with pytest.raises(ReplayError, match=r"without calibration files for cam0, cam1, cam2, cam3"):
        run(parser.parse_args([str(rrd)]))


@given(
    first_ns=st.integers(0, 2**63 - 1),
    now_ns=st.integers(0, 2**63 - 1),
    period_ns=st.integers(1, 10**11),
)
def test_the_restamping_shift_is_whole_periods_onto_the_clock_either_way(
    first_ns: int, now_ns: int, period_ns: int
) -> None:
    shift = restamp_shift_ns(first_ns, now_ns, period_ns)
    assert shift % period_ns == 0
    assert abs(first_ns + shift - now_ns) * 2 <= period_ns


def test_publish_brings_a_recording_from_ahead_of_the_clock_back_onto_it(tmp_path: Path) -> None:
    """The simulated room's clock starts in 2027: replayed in 2026 its observations are
    shifted back by whole code periods, not left in the future."""
    room = load_room(EXAMPLE)
    period = code_period_ns(room)
    in_2027 = 1_798_761_600 * 10**9  # 2027-01-01 UTC
    messages = timed_recording(room, tmp_path / "ahead.rrd", [0.001] * 3, start_ns=in_2027)
    now = in_2027 - 400 * 86_400 * 10**9 + period // 3  # 400 days before
    bus = LocalBus()
    got: list[bytes] = []
    bus.subscribe("space/demo/**", lambda k, p: got.append(p))
    done = publish_recording(
        messages, bus, speed=100.0, restamp_period_ns=period, now_ns=lambda: now
    )
    assert done.shift_ns < 0 and done.shift_ns % period == 0
    stamps = [decode(p).timestamp_ns for p in got]
    assert stamps == [m.timestamp_ns + done.shift_ns for m in messages]
    assert abs(stamps[0] - now) <= period // 2
