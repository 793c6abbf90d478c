"""The camera node: in-process on a LocalBus (faults, retries, replays), and end to end as a
real process on a loopback Zenoh network (router + client sessions) with a schema check."""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import cv2
import jsonschema
import numpy as np
import pytest
from clock_support import HeldClock

from space.camera_step import make_step
from space.config import ZenohSettings, dump_room
from space.errors import ConfigError
from space.frames import FrameFolderWriter
from space.messages import (
    CameraStatus,
    ClockWait,
    Observation,
    camera_status_key,
    clock_wait_key,
    decode,
    observations_key,
    preview_key,
    schema_document,
)
from space.nodes.camera import NodeOptions, main
from space.nodes.simtime import _camera as simtime_camera
from space.processes import free_port
from space.runtime import stop_on_signals
from space.sources import Capture, FrameSource, SimulatedClock, SourceError
from space.sources.folder import FolderFrameSource
from space.sources.sim import SimFrameSource
from space.transport import LocalBus, open_transport

FAST = NodeOptions(status_period_s=0.05, backoff_initial_s=0.01, backoff_max_s=0.04)


class Recorder:
    """Every message a LocalBus carries, decoded, by kind."""

    def __init__(self, bus: LocalBus, room: str, camera: str) -> None:
        self.observations: list[Observation] = []
        self.statuses: list[CameraStatus] = []
        bus.subscribe(observations_key(room, camera), lambda k, p: self.observations.append(
            decode(p, Observation)))  # fmt: skip
        bus.subscribe(camera_status_key(room, camera), lambda k, p: self.statuses.append(
            decode(p, CameraStatus)))  # fmt: skip


class FlakySource(FrameSource):
    """A simulated camera that cannot be opened the first ``open_failures`` times and whose
    captures fail (as a camera unplugged and plugged back) for brackets in ``lost``."""

    def __init__(self, inner: FrameSource, open_failures: int = 0, lost=(), wrong=()) -> None:
        self.inner = inner
        self.open_failures = open_failures
        self.lost = set(lost)
        self.wrong = set(wrong)
        self.opens = 0
        self.closes = 0
        self.brackets = 0

    def describe(self) -> str:
        return "flaky " + self.inner.describe()

    def open(self) -> None:
        self.opens += 1
        if self.opens <= self.open_failures:
            raise SourceError(f"{self.describe()}: device not found (attempt {self.opens})")
        self.inner.open()

    def close(self) -> None:
        self.closes += 1
        self.inner.close()

    def capture(self, exposure_s: float) -> Capture:
        return self.inner.capture(exposure_s)

    def capture_bracket(self, exposures_s) -> list[Capture]:
        index = self.brackets
        self.brackets += 1
        if index in self.lost:
            raise OSError("USB device disconnected")
        captures = self.inner.capture_bracket(exposures_s)
        if index in self.wrong:
            return [replace(c, image=c.image[:480, :640]) for c in captures]
        return captures


def bracketed(room, observations: str = "bracket"):
    """``room`` with every camera publishing ``observations`` ("bracket": one observation per
    bracket; "frame": one per frame)."""
    cameras = tuple(replace(c, observations=observations) for c in room.cameras)
    return replace(room, cameras=cameras)


def sim_source(room, camera_id="cam0", start_ns=10**9):
    clock = SimulatedClock(start_ns)
    return SimFrameSource(room, camera_id, clock=clock), clock


@pytest.mark.slow
def test_node_publishes_one_observation_per_bracket_and_status(room_calibration):
    room = bracketed(room_calibration)
    bus = LocalBus()
    got = Recorder(bus, room.room, "cam0")
    source, clock = sim_source(room)
    seen: list[tuple] = []
    stats = main(
        room, "cam0", source=source, transport=bus, clock=clock,
        options=replace(FAST, max_brackets=5), on_bracket=lambda c, r: seen.append((c, r)),
    )  # fmt: skip
    assert [o.sequence for o in got.observations] == [0, 1, 2, 3, 4]
    assert stats.brackets == 5 and stats.frames == 20 and stats.errors == 0
    stamps = [o.timestamp_ns for o in got.observations]
    assert stamps == sorted(stamps) and stamps[0] > 10**9
    # paced at the configured 25 Hz in simulated time (brackets take longer: as fast as that)
    assert np.all(np.diff(stamps) >= 40_000_000)
    assert any(o.spots for o in got.observations)
    assert seen, "nothing to check"
    for captures, result in seen:
        assert result.observation in got.observations
        assert len(captures) == 4 and captures[0].truth is not None
    assert got.statuses[-1].state == "stopped"
    assert got.statuses[-1].brackets == 5 and got.statuses[-1].frames == 20
    assert got.statuses[-1].source.startswith("sim camera cam0")


@pytest.mark.slow
def test_node_publishes_every_frame_as_it_is_read_out(room_calibration):
    """Per-frame observations: one per frame, in capture order, each at its frame's time; the
    bracket callback once per bracket, the status counting both."""
    room = bracketed(room_calibration, "frame")
    bus = LocalBus()
    got = Recorder(bus, room.room, "cam0")
    source, clock = sim_source(room)
    seen = []
    options = replace(FAST, max_brackets=2)
    stats = main(room, "cam0", source=source, transport=bus, clock=clock, options=options,
                 on_bracket=lambda c, r: seen.append(c))  # fmt: skip
    assert [(o.sequence, o.frame_index) for o in got.observations] == [
        (b, i) for b in range(2) for i in range(4)
    ]
    assert stats.brackets == 2 and stats.frames == 8 and stats.errors == 0
    stamps = [c.timestamp_ns for captures in seen for c in captures]
    assert [o.timestamp_ns for o in got.observations] == stamps
    assert all(o.spots for o in got.observations)
    assert all(s.distance_m is None for s in got.observations[0].spots)
    assert all(s.range_frames == (0, 1, 2, 3) for s in got.observations[3].spots)


@pytest.mark.slow
def test_previews_are_downscaled_longest_exposures_at_the_configured_rate(room_calibration):
    """Two previews a second of capture time at ten brackets a second: the first bracket's,
    then one on each half-second after it; each decodes to the longest exposure reduced to
    320 x 256 by blocks, every block its brightest pixel (the spots stay visible)."""
    room = bracketed(room_calibration)
    bus = LocalBus()
    got = Recorder(bus, room.room, "cam0")
    previews: list[tuple[int, np.ndarray]] = []  # (bracket sequence, decoded image)
    bus.subscribe(preview_key(room.room, "cam0"), lambda k, p: previews.append(
        (got.observations[-1].sequence, cv2.imdecode(np.frombuffer(p, np.uint8), -1))))  # fmt: skip
    brackets: list[list] = []
    source, clock = sim_source(room)
    main(
        room, "cam0", source=source, transport=bus, clock=clock,
        options=replace(FAST, max_brackets=16, preview_hz=2.0),
        on_bracket=lambda c, r: brackets.append(c),
    )  # fmt: skip
    longest = [max(c, key=lambda x: x.exposure_s) for c in brackets]
    start = longest[0].timestamp_ns
    assert longest[-1].timestamp_ns - start > 1_000_000_000  # 1.5 s: 0, 0.5, 1.0 s (and 1.5)
    expected = [0]
    for seq, capture in enumerate(longest):
        if capture.timestamp_ns >= start + 500_000_000 * len(expected):
            expected.append(seq)
    assert [seq for seq, _ in previews] == expected and len(expected) >= 3
    for seq, image in previews:
        frame = longest[seq].image
        assert image.shape == (256, 320) and image.dtype == np.uint8
        assert np.array_equal(image, frame.reshape(256, 4, 320, 4).max(axis=(1, 3)))
    background = int(np.median(longest[0].image))
    assert max(int(image.max()) for _, image in previews) > 4 * background


@pytest.mark.slow
def test_no_previews_at_rate_zero(room_calibration):
    room = bracketed(room_calibration)
    bus = LocalBus()
    sent = []
    bus.subscribe(preview_key(room.room, "cam1"), lambda k, p: sent.append(p))
    source, clock = sim_source(room, "cam1")
    stats = main(room, "cam1", source=source, transport=bus, clock=clock,
                 options=replace(FAST, max_brackets=3, preview_hz=0.0))  # fmt: skip
    assert stats.brackets == 3 and sent == []
    with pytest.raises(ConfigError, match=r"preview rate -1\.0 Hz: must be >= 0"):
        NodeOptions(preview_hz=-1.0)


@pytest.mark.slow
def test_failing_source_is_retried_with_backoff_and_the_status_says_so(room_calibration):
    room = bracketed(room_calibration)
    bus = LocalBus()
    got = Recorder(bus, room.room, "cam1")
    inner, clock = sim_source(room, "cam1")
    flaky = FlakySource(inner, open_failures=2, lost={1, 2, 3})
    stats = main(
        room, "cam1", source=flaky, transport=bus, clock=clock,
        options=replace(FAST, max_brackets=3, reopen_after=3),
    )  # fmt: skip
    assert stats.brackets == 3 and stats.errors == 5
    retrying = [s for s in got.statuses if s.state == "retrying"]
    assert retrying[0].last_error.endswith("device not found (attempt 1)")
    assert any(s.last_error == "OSError: USB device disconnected" for s in retrying)
    # three lost brackets in a row: the source was closed and opened again
    assert flaky.opens == 4 and flaky.closes >= 2
    assert [o.sequence for o in got.observations] == [0, 1, 2]
    assert got.statuses[-1].state == "stopped" and got.statuses[-1].errors == 5


@pytest.mark.slow
def test_wrong_frames_are_named_and_the_node_recovers(room_calibration):
    room = bracketed(room_calibration)
    bus = LocalBus()
    got = Recorder(bus, room.room, "cam2")
    inner, clock = sim_source(room, "cam2")
    stats = main(
        room, "cam2", source=FlakySource(inner, wrong={0}), transport=bus, clock=clock,
        options=replace(FAST, max_brackets=2),
    )  # fmt: skip
    failed = [s for s in got.statuses if s.state == "failed"]
    assert failed and "frame 0 of the bracket: frame is 640x480 px" in failed[0].last_error
    assert stats.errors == 1 and stats.brackets == 2
    assert any(s.state == "ok" for s in got.statuses[got.statuses.index(failed[0]) :])


@pytest.mark.slow
def test_stop_event_ends_a_node_that_never_gets_a_camera(room_calibration):
    room = bracketed(room_calibration)
    bus = LocalBus()
    got = Recorder(bus, room.room, "cam3")
    inner, clock = sim_source(room, "cam3")
    stop = threading.Event()
    never = FlakySource(inner, open_failures=10**9)
    runner = threading.Thread(
        target=main, args=(room, "cam3"), daemon=True,
        kwargs=dict(source=never, transport=bus, clock=clock, stop_event=stop, options=FAST),
    )  # fmt: skip
    runner.start()
    deadline = time.monotonic() + 10
    while never.opens < 4 and time.monotonic() < deadline:
        time.sleep(0.01)
    stop.set()
    runner.join(5)
    assert not runner.is_alive()
    assert never.opens >= 4
    assert got.observations == []
    assert got.statuses[-1].state == "stopped" and got.statuses[-1].errors == never.opens


@pytest.mark.slow
def test_stop_during_a_frame_ends_the_node_at_once_without_an_error(room_calibration):
    """A simulated camera waiting on a room clock that does not move: the stop request ends
    the wait, the half-made bracket is dropped and the node stops cleanly."""
    room = bracketed(room_calibration)
    bus = LocalBus()
    got = Recorder(bus, room.room, "cam0")
    stop = threading.Event()
    clock = HeldClock(10**9, hold_s=30.0)
    source = SimFrameSource(room, "cam0", clock=clock, stop=stop)
    timer = threading.Timer(0.5, stop.set)
    timer.start()
    start = time.monotonic()
    stats = main(room, "cam0", source=source, transport=bus, clock=clock, stop_event=stop,
                 options=FAST)  # fmt: skip
    timer.join()
    assert time.monotonic() - start < 5.0
    assert stats.errors == 0 and stats.brackets == 0 and got.observations == []
    assert got.statuses[-1].state == "stopped" and got.statuses[-1].errors == 0


@pytest.mark.slow
def test_a_node_on_the_shared_clock_stops_within_a_second(room_calibration, capsys):
    """``space.nodes.simtime camera``: a frame waits for a room time no one grants (the room's
    conductor gone); the stop request ends that wait instead of the clock's grace of 2 s."""
    room = bracketed(room_calibration)
    bus = LocalBus()
    got = Recorder(bus, room.room, "cam0")
    waits: list[ClockWait] = []
    asked = threading.Event()

    def on_wait(key: str, payload: bytes) -> None:
        waits.append(decode(payload, ClockWait))
        asked.set()

    bus.subscribe(clock_wait_key(room.room, "cam0"), on_wait)
    stop = threading.Event()
    args = argparse.Namespace(camera="cam0", start_ns=10**9)
    node = threading.Thread(target=simtime_camera, args=(args, room, bus, stop), daemon=True)
    node.start()
    assert asked.wait(60)  # the first frame is rendered and waits for its time
    assert waits[0].waiting_ns > args.start_ns
    stop.set()
    stopping = time.monotonic()
    node.join(10)
    assert not node.is_alive()
    assert time.monotonic() - stopping < 1.0
    assert capsys.readouterr().out.splitlines()[0] == "ready"
    assert got.observations == []
    assert got.statuses[-1].state == "stopped" and got.statuses[-1].errors == 0
    assert waits[-1].waiting_ns is None  # the clock said it was leaving


@pytest.mark.slow
def test_folder_replay_gives_the_observations_of_the_live_run(room_calibration, tmp_path):
    """Recorded brackets replay through the same path: the same spots as when captured; a
    gap in the recording is one named error; the end of the recording stops the node."""
    room = bracketed(room_calibration)
    live_bus = LocalBus()
    live = Recorder(live_bus, room.room, "cam0")
    source, clock = sim_source(room)
    records = []
    main(
        room, "cam0", source=source, transport=live_bus, clock=clock,
        options=replace(FAST, max_brackets=4), on_bracket=lambda c, r: records.append(c),
        step=make_step(room, "cam0", adapt=False),
    )  # fmt: skip
    with FrameFolderWriter(tmp_path) as writer:
        for b, captures in enumerate(records):
            for c in captures:
                if (b, round(c.exposure_s, 4)) == (2, 0.01):
                    continue
                writer.add(c.image, camera="cam0", bracket=b, timestamp_ns=c.timestamp_ns,
                           exposure_s=c.exposure_s, current_ma=5.0)  # fmt: skip
    bus = LocalBus()
    replay = Recorder(bus, room.room, "cam0")
    stats = main(
        room, "cam0", source=FolderFrameSource(tmp_path, "cam0", resolution_px=(1280, 1024)),
        transport=bus, options=FAST,
    )  # fmt: skip
    assert stats.brackets == 3 and stats.errors == 1
    assert any("bracket 2 of camera 'cam0' has no frame at 10 ms" in (s.last_error or "")
               for s in replay.statuses)  # fmt: skip
    kept = [o for o in live.observations if o.sequence != 2]
    assert [o.timestamp_ns for o in replay.observations] == [o.timestamp_ns for o in kept]
    for a, b in zip(replay.observations, kept, strict=True):
        assert a.spots == b.spots and not a.adapted
    assert replay.statuses[-1].state == "stopped"


@pytest.mark.slow
def test_a_node_nobody_listens_to_warns_once_and_runs(room_calibration, caplog):
    room = bracketed(room_calibration)
    bus = LocalBus()
    statuses: list[bytes] = []
    bus.subscribe(camera_status_key(room.room, "cam1"), lambda k, p: statuses.append(p))
    source, clock = sim_source(room, "cam1")
    with caplog.at_level(logging.WARNING, logger="space.camera"):
        stats = main(room, "cam1", source=source, transport=bus, clock=clock,
                     options=replace(FAST, max_brackets=2))  # fmt: skip
    warned = [r.getMessage() for r in caplog.records if "no subscriber" in r.getMessage()]
    assert warned == [
        f"camera cam1: no subscriber of {observations_key(room.room, 'cam1')} within 3 s; "
        "publishing anyway"
    ]
    assert stats.brackets == 2 and stats.errors == 0 and statuses
    caplog.clear()
    got = Recorder(bus, room.room, "cam1")
    source, clock = sim_source(room, "cam1")
    with caplog.at_level(logging.WARNING, logger="space.camera"):
        main(room, "cam1", source=source, transport=bus, clock=clock,
             options=replace(FAST, max_brackets=1))  # fmt: skip
    assert not [r for r in caplog.records if "no subscriber" in r.getMessage()]
    assert [o.sequence for o in got.observations] == [0]
    with pytest.raises(ConfigError, match=r"subscriber wait -1\.0 s: must be >= 0"):
        NodeOptions(subscriber_wait_s=-1.0)


# ----------------------------------------------------------------------------- end to end


def test_sigint_and_sigterm_set_the_stop_event_instead_of_raising():
    # What was there before comes back (a process started in the background by a shell
    # without job control begins with SIGINT ignored, not with Python's handler).
    before = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    for sig in (signal.SIGINT, signal.SIGTERM):
        stop = threading.Event()
        with stop_on_signals(stop):
            os.kill(os.getpid(), sig)
            assert stop.wait(10)
    assert {sig: signal.getsignal(sig) for sig in before} == before


@pytest.mark.slow
def test_the_first_observation_waits_for_a_subscriber_on_zenoh(room_calibration):
    """A subscriber that comes while the node waits gets its first observation, sequence 0
    (without the wait it is published, to nobody, as soon as its frames are rendered)."""
    room = bracketed(room_calibration)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    client = ZenohSettings(mode="client", connect=(endpoint,))
    sequences: list[int] = []

    def on_observation(key: str, payload: bytes) -> None:
        sequences.append(decode(payload, Observation).sequence)

    with (
        open_transport(ZenohSettings(mode="router", listen=(endpoint,))),
        open_transport(client) as listener,
        open_transport(client) as bus,
    ):
        source, clock = sim_source(room, "cam2")
        node = threading.Thread(target=main, args=(room, "cam2"), kwargs=dict(
            source=source, transport=bus, clock=clock,
            options=replace(FAST, max_brackets=2, subscriber_wait_s=30.0)))  # fmt: skip
        node.start()
        time.sleep(0.5)
        listener.subscribe(observations_key(room.room, "cam2"), on_observation)
        node.join(60)
        assert not node.is_alive()
        deadline = time.monotonic() + 5
        while len(sequences) < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
    assert sequences == [0, 1]


@pytest.mark.slow
def test_a_stop_ends_the_wait_for_a_subscriber(room_calibration, caplog):
    room = bracketed(room_calibration)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stop = threading.Event()
    with (
        open_transport(ZenohSettings(mode="router", listen=(endpoint,))),
        open_transport(ZenohSettings(mode="client", connect=(endpoint,))) as bus,
        caplog.at_level(logging.WARNING, logger="space.camera"),
    ):
        source, clock = sim_source(room, "cam3")
        result: list = []
        node = threading.Thread(target=lambda: result.append(main(
            room, "cam3", source=source, transport=bus, clock=clock, stop_event=stop,
            options=replace(FAST, subscriber_wait_s=600.0))))  # fmt: skip
        node.start()
        time.sleep(0.3)
        stop.set()
        node.join(10)
        assert not node.is_alive()
    assert result[0].brackets == 0 and result[0].errors == 0 and result[0].state == "stopped"
    assert not [r for r in caplog.records if "no subscriber" in r.getMessage()]


@pytest.mark.slow
def test_node_process_on_loopback_zenoh_publishes_schema_valid_messages(room_calibration, tmp_path):
    room = bracketed(room_calibration)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    client = ZenohSettings(mode="client", connect=(endpoint,), connect_timeout_s=10.0)
    config = dump_room(replace(room, zenoh=client), tmp_path / "room.toml")
    observation_schema = schema_document(Observation)
    status_schema = schema_document(CameraStatus)
    observations: list[dict] = []
    statuses: list[dict] = []
    received = threading.Event()

    def on_observation(key: str, payload: bytes) -> None:
        observations.append(json.loads(payload))
        if len(observations) >= 3:
            received.set()

    with (
        open_transport(ZenohSettings(mode="router", listen=(endpoint,))),
        open_transport(ZenohSettings(mode="client", connect=(endpoint,))) as bus,
    ):
        bus.subscribe(observations_key(room.room, "cam1"), on_observation)
        bus.subscribe(camera_status_key(room.room, "cam1"),
                      lambda k, p: statuses.append(json.loads(p)))  # fmt: skip
        node = subprocess.Popen(
            [sys.executable, "-m", "space.nodes.camera", "--config", str(config),
             "--camera", "cam1", "--simulated-time", "--log-level", "WARNING"],
            cwd=Path(__file__).resolve().parents[1], stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )  # fmt: skip
        try:
            assert received.wait(60), node.stderr.read() if node.poll() is not None else ""
            node.send_signal(signal.SIGTERM)
            code = node.wait(10)
        finally:
            if node.poll() is None:
                node.kill()
                node.wait(5)
        deadline = time.monotonic() + 5
        while not (statuses and statuses[-1]["state"] == "stopped"):
            assert time.monotonic() < deadline, statuses[-1:]
            time.sleep(0.01)
    assert code == 0, node.stderr.read()
    for message in observations:
        jsonschema.validate(message, observation_schema)
    for message in statuses:
        jsonschema.validate(message, status_schema)
    sequences = [m["sequence"] for m in observations]
    assert sequences == list(range(len(sequences)))
    assert any(m["spots"] for m in observations)
    assert all(
        s["distance_m"] is None or s["distance_m"] > 0 for m in observations for s in m["spots"]
    )
    assert statuses[-1]["brackets"] == len(observations)
