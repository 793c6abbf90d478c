"""The fusion node: on a LocalBus fed with synthetic observations of the example room (positions,
queryable, replay equivalence, every kind of bad input counted by reason, a camera going
silent), and end to end on loopback Zenoh with camera-node and fusion-node processes."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import jsonschema
import numpy as np
import pytest

from space.apps import watch
from space.apps.bench.recorder import synthetic_traffic, write_synthetic_room
from space.client import latest_positions, subscribe_positions
from space.config import ZenohSettings, dump_room, load_room
from space.fusion.step import FusionStep, camera_models
from space.messages import (
    FusionStatus,
    Observation,
    Position,
    decode,
    encode,
    fusion_status_key,
    observations_key,
    position_key,
    schema_document,
)
from space.nodes.fusion import FusionNode, main
from space.processes import free_port
from space.sources.clock import SimulatedClock
from space.transport import LocalBus, open_transport

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "deploy" / "room.example.toml"
START_NS = 1000 * 10**9


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The example room with synthetic calibrated cameras and 12 s of its traffic."""
    room = write_synthetic_room(load_room(EXAMPLE), tmp_path_factory.mktemp("fusion-node"))
    cameras = camera_models(room)
    traffic = list(synthetic_traffic(room, cameras, duration_s=12.0, seed=5))
    return {"room": room, "cameras": cameras, "traffic": traffic}


class Harness:
    """A fusion node on a LocalBus with a simulated clock, and everything it publishes."""

    def __init__(self, synthetic: dict) -> None:
        self.room = synthetic["room"]
        self.bus = LocalBus()
        self.clock = SimulatedClock(START_NS)
        self.node = FusionNode(self.room, synthetic["cameras"], clock=self.clock)
        self.node.start(self.bus)
        self.positions: list[tuple[str, Position]] = []
        self.bus.subscribe(
            "space/demo/robots/*/position",
            lambda k, p: self.positions.append((k, decode(p, Position))),
        )

    def feed(self, traffic, skip_camera: str | None = None) -> list[tuple[Position, dict]]:
        """Publish observations (the clock following their capture times); returns each
        position published with the truth at its observation."""
        out = []
        for key, obs, truth in traffic:
            if obs.camera == skip_camera:
                continue
            self.clock.sleep_until(obs.timestamp_ns)
            before = len(self.positions)
            self.bus.publish(key, encode(obs))
            out += [(pos, truth) for _, pos in self.positions[before:]]
        return out


def errors_m(published: list[tuple[Position, dict]]) -> dict[str, np.ndarray]:
    """Per bound robot, the 3D errors of its positions against the truth."""
    out: dict[str, list[float]] = {}
    for pos, truth in published:
        if pos.identity_bound:
            error = np.linalg.norm(np.asarray(pos.position_m) - truth[pos.robot])
            out.setdefault(pos.robot, []).append(float(error))
    return {name: np.asarray(v) for name, v in out.items()}


def test_positions_are_published_bound_and_accurate_and_the_queryable_answers_the_latest(
    synthetic: dict,
) -> None:
    h = Harness(synthetic)
    published = h.feed(synthetic["traffic"])
    assert all(key == position_key("demo", pos.robot) for key, pos in h.positions)
    errors = errors_m(published)
    assert set(errors) == {"alpha", "bravo", "charlie"}
    for name, e in errors.items():
        late = e[len(e) // 2 :]  # after the filters have settled
        assert np.sqrt(np.mean(late**2)) < 0.005, name
    assert h.node.stats.observations == len(synthetic["traffic"])
    assert h.node.stats.positions == len(h.positions)

    latest = latest_positions(h.room, transport=h.bus)
    assert set(latest) == {"alpha", "bravo", "charlie"}
    last_published = {pos.robot: pos for _, pos in h.positions}
    assert latest, "nothing to check"
    for name, pos in latest.items():
        assert pos == last_published[name]
    only = latest_positions(h.room, "bravo", transport=h.bus)
    assert list(only) == ["bravo"]
    assert latest_positions(h.room, "nobody", transport=h.bus) == {}


def test_unbound_tracks_are_forgotten_by_the_queryable_once_bound(synthetic: dict) -> None:
    h = Harness(synthetic)
    h.feed(synthetic["traffic"])
    names = {pos.robot for _, pos in h.positions}
    assert any(name.startswith("track-") for name in names)  # before the codes were read
    assert set(latest_positions(h.room, transport=h.bus)) == {"alpha", "bravo", "charlie"}


def test_replaying_the_observations_through_the_step_reproduces_the_published_positions(
    synthetic: dict,
) -> None:
    h = Harness(synthetic)
    h.feed(synthetic["traffic"])
    step = FusionStep(synthetic["room"], synthetic["cameras"])
    replayed = [pos for _, obs, _ in synthetic["traffic"] for pos in step(obs)]
    live = [pos for _, pos in h.positions]
    assert len(replayed) == len(live)
    for a, b in zip(replayed, live, strict=True):
        assert (a.robot, a.timestamp_ns) == (b.robot, b.timestamp_ns)
        assert math.dist(a.position_m, b.position_m) < 1e-3


def test_the_step_hands_each_position_on_as_soon_as_it_is_made(synthetic: dict) -> None:
    """A node puts each position before the step makes the next and before its range check:
    the positions handed on are those returned, in order, and the range check has not yet
    taken the observation's samples when any of them is."""
    step = FusionStep(synthetic["room"], synthetic["cameras"])
    handed, checked_after = [], 0
    for _, obs, _ in synthetic["traffic"]:
        before = sum(step.range_check.samples().values())
        seen: list[tuple[Position, int]] = []

        def publish(pos: Position, seen=seen) -> None:
            seen.append((pos, sum(step.range_check.samples().values())))

        returned = step(obs, publish)
        assert [pos for pos, _ in seen] == returned
        assert all(count == before for _, count in seen)
        checked_after += sum(step.range_check.samples().values()) > before and bool(seen)
        handed += returned
    assert len(handed) > 1000 and checked_after > 100  # the range check did run after them


def _observation_json(obs: Observation) -> dict:
    return json.loads(encode(obs))


def bad_inputs(room: str, obs: Observation) -> dict[str, list[tuple[str, bytes]]]:
    """For each drop reason, (key, payload) pairs that must be dropped for it."""
    key = observations_key(room, obs.camera)
    good = _observation_json(obs)
    v2 = {**good, "schema": "space.observation/2"}
    missing = {k: v for k, v in good.items() if k != "sequence"}
    text = json.dumps(good)
    ref = f'"reference_exposure_s": {json.dumps(good["reference_exposure_s"])}'
    assert ref in text
    nan = text.replace(ref, '"reference_exposure_s": NaN')
    spot = good["spots"][0]
    inf = {**good, "spots": [{**spot, "u_px": 1e999}]}
    other_camera = {**good, "camera": "cam9"}
    other_room = {**good, "room": "lab"}
    past = {**good, "timestamp_ns": obs.timestamp_ns - 10 * 10**9}
    future = {**good, "timestamp_ns": obs.timestamp_ns + 10 * 10**9}
    return {
        "malformed_json": [(key, b"{not json"), (key, b"\xff\xfe"), (key, b"[1, 2]")],
        "unsupported_version": [(key, json.dumps(v2).encode())],
        "unknown_schema": [(key, json.dumps({**good, "schema": "space.telemetry/1"}).encode())],
        "invalid_field": [(key, json.dumps(missing).encode()),
                          (key, json.dumps({**good, "spots": [{**spot, "flags": None}]}).encode())],
        "non_finite": [(key, nan.encode()), (key, json.dumps(inf).encode())],
        "unknown_camera": [(observations_key(room, "cam9"), json.dumps(other_camera).encode())],
        "key_mismatch": [(observations_key(room, "cam3" if obs.camera != "cam3" else "cam2"),
                          text.encode())],
        "wrong_room": [(key, json.dumps(other_room).encode())],
        "stale_timestamp": [(key, json.dumps(past).encode())],
        "future_timestamp": [(key, json.dumps(future).encode())],
    }  # fmt: skip


def test_each_kind_of_bad_input_is_dropped_counted_by_reason_and_the_node_goes_on(
    synthetic: dict, caplog: pytest.LogCaptureFixture
) -> None:
    h = Harness(synthetic)
    traffic = synthetic["traffic"]
    half = len(traffic) // 2
    h.feed(traffic[:half])
    statuses: list[FusionStatus] = []
    h.bus.subscribe(fusion_status_key("demo"), lambda k, p: statuses.append(decode(p)))
    sample = next(obs for _, obs, _ in traffic[half:] if obs.spots)
    h.clock.sleep_until(sample.timestamp_ns)
    cases = bad_inputs("demo", sample)
    before = len(h.positions)
    with caplog.at_level(logging.WARNING, logger="space.fusion"):
        for pairs in cases.values():
            for key, payload in pairs:
                h.bus.publish(key, payload)
    assert len(h.positions) == before
    h.node.publish_status()
    dropped = dict(statuses[-1].dropped)
    assert dropped == {reason: len(pairs) for reason, pairs in cases.items()}
    assert h.node.stats.observations == half
    assert h.bus.callback_errors == 0
    published = [pos for pos, _ in h.feed(traffic[half:])]
    assert {pos.robot for pos in published} == {"alpha", "bravo", "charlie"}
    clean = Harness(synthetic)
    clean.feed(traffic[:half])
    assert published == [pos for pos, _ in clean.feed(traffic[half:])]  # as if nothing came


def test_a_flood_of_bad_messages_is_logged_sparsely(
    synthetic: dict, caplog: pytest.LogCaptureFixture
) -> None:
    h = Harness(synthetic)
    key = observations_key("demo", "cam0")
    with caplog.at_level(logging.WARNING, logger="space.fusion"):
        for _ in range(150):
            h.bus.publish(key, b"garbage")
    assert h.node.stats.dropped == {"malformed_json": 150}
    lines = [r.getMessage() for r in caplog.records if r.name == "space.fusion"]
    assert len(lines) == 3  # the 1st, 10th and 100th
    assert "malformed_json" in lines[0] and "(100 so far)" in lines[-1]


def test_a_late_observation_is_dropped_as_late(synthetic: dict) -> None:
    h = Harness(synthetic)
    traffic = synthetic["traffic"]
    h.feed(traffic[:200])
    key, obs, _ = traffic[100]
    old = dataclasses.replace(obs, sequence=obs.sequence + 10**6)
    h.bus.publish(key, encode(old))  # ~1 s behind the newest: beyond the tracker's lag
    assert h.node.stats.dropped == {"late": 1}


def test_a_silent_camera_is_named_missing_while_the_others_keep_tracking(synthetic: dict) -> None:
    h = Harness(synthetic)
    traffic = synthetic["traffic"]
    half = len(traffic) // 2
    h.feed(traffic[:half])
    assert h.node.status().missing_cameras == ()
    published = h.feed(traffic[half:], skip_camera="cam2")
    status = h.node.status()
    assert status.missing_cameras == ("cam2",)
    assert status.tracks == 3
    last_cam2 = max(obs.timestamp_ns for _, obs, _ in traffic[:half] if obs.camera == "cam2")
    assert status.cameras["cam2"] == last_cam2
    horizon_ns = last_cam2 + round(1.1e9)  # the tracks' camera lists forget cam2 after 1 s
    tail = [(p, t) for p, t in published if p.timestamp_ns > horizon_ns]
    assert {p.robot for p, _ in tail} == {"alpha", "bravo", "charlie"}
    assert all("cam2" not in p.cameras and p.identity_bound for p, _ in tail)
    for name, e in errors_m(tail).items():
        assert np.median(e) < 0.003 and np.mean(e < 0.01) > 0.95, name


def test_main_publishes_status_until_stopped_and_stops_within_a_second(synthetic: dict) -> None:
    room = synthetic["room"]
    bus = LocalBus()
    statuses: list[FusionStatus] = []
    bus.subscribe(fusion_status_key("demo"), lambda k, p: statuses.append(decode(p)))
    stop, ready = threading.Event(), threading.Event()
    clock = SimulatedClock(START_NS)
    result = {}

    def target() -> None:
        result["stats"] = main(
            room, transport=bus, cameras=synthetic["cameras"], stop_event=stop, clock=clock,
            status_period_s=0.05, on_ready=lambda node: ready.set(),
            queue_size=200, max_queue_wait_s=None,  # the burst below is never overload
        )  # fmt: skip

    thread = threading.Thread(target=target)
    thread.start()
    assert ready.wait(5)
    for key, obs, _ in synthetic["traffic"][:100]:
        clock.sleep_until(obs.timestamp_ns)
        bus.publish(key, encode(obs))
    time.sleep(0.2)
    stop.set()
    thread.join(1.0)
    assert not thread.is_alive()
    assert result["stats"].observations == 100
    assert len(statuses) >= 3
    assert statuses[0].missing_cameras == ()
    assert statuses[-1].cameras.keys() == {"cam0", "cam1", "cam2", "cam3"}
    assert sum(s.observations_per_s for s in statuses) > 0
    count = len(statuses)
    bus.publish(*synthetic["traffic"][100][:1], encode(synthetic["traffic"][100][1]))
    assert result["stats"].observations == 100  # unsubscribed
    assert len(statuses) == count


def test_main_names_a_silent_camera_at_its_timeout_not_at_the_next_status(synthetic) -> None:
    room = synthetic["room"]
    bus = LocalBus()
    statuses: list[tuple[float, FusionStatus]] = []
    bus.subscribe(
        fusion_status_key("demo"), lambda k, p: statuses.append((time.monotonic(), decode(p)))
    )
    stop, ready = threading.Event(), threading.Event()
    clock = SimulatedClock(START_NS)
    thread = threading.Thread(
        target=main,
        args=(room,),
        kwargs=dict(transport=bus, cameras=synthetic["cameras"], stop_event=stop, clock=clock,
                    status_period_s=600.0, on_ready=lambda node: ready.set(), queue_size=0),
    )  # fmt: skip
    thread.start()
    try:
        assert ready.wait(5)
        traffic = synthetic["traffic"]
        half = len(traffic) // 2
        for key, obs, _ in traffic:
            if obs.camera == "cam2" and obs.timestamp_ns > traffic[half][1].timestamp_ns:
                continue
            clock.sleep_until(obs.timestamp_ns)
            bus.publish(key, encode(obs))
        last_cam2_ns = max(o.timestamp_ns for _, o, _ in traffic[:half] if o.camera == "cam2")
        assert clock.now_ns() > last_cam2_ns + round(room.fusion.camera_timeout_s * 1e9)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not any(s.missing_cameras for _, s in statuses):
            time.sleep(0.02)
    finally:
        stopped = time.monotonic()
        stop.set()
        thread.join(5)
    named = [s for t, s in statuses if s.missing_cameras and t < stopped]
    assert named and named[0].missing_cameras == ("cam2",)  # long before a 600 s period
    assert statuses[0][1].missing_cameras == ()


# ----------------------------------------------------------------------------- end to end


def spawn(log: Path, *argv: str) -> subprocess.Popen:
    """``python -m argv...`` with its output in ``log``."""
    with log.open("w") as out:
        return subprocess.Popen(
            [sys.executable, "-m", *argv], cwd=ROOT, stdout=out, stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )  # fmt: skip


def watch_args(config: Path, *, count: int) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    watch.add_arguments(parser)
    return parser.parse_args(["--config", str(config), "--count", str(count)])


def nearest_robot_m(room, pos: Position) -> float:
    """Distance from a position to the nearest robot's true IRED position at its time."""
    t_s = pos.timestamp_ns * 1e-9
    return min(math.dist(pos.position_m, r.position_m(t_s)) for r in room.robots)


@pytest.mark.slow
def test_fusion_node_on_loopback_zenoh_fed_by_camera_nodes_serves_valid_positions(
    room_calibration, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    room = room_calibration
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    client = ZenohSettings(mode="client", connect=(endpoint,), connect_timeout_s=10.0)
    config = dump_room(dataclasses.replace(room, zenoh=client), tmp_path / "room.toml")
    schema = schema_document(Position)
    received: list[Position] = []
    enough = threading.Event()

    def on_position(pos: Position) -> None:
        received.append(pos)
        # Tracks just born from bearing and range, before the robots' level codes are read,
        # can be decimetres off; enough is six positions and one of them on a robot.
        if len(received) >= 6 and min(nearest_robot_m(room, p) for p in received) < 0.05:
            enough.set()

    raw: list[dict] = []
    statuses: list[FusionStatus] = []
    procs: dict[str, subprocess.Popen] = {}

    def logs() -> str:
        return "\n".join(f"{n}: {(tmp_path / f'{n}.log').read_text()[-2000:]}" for n in procs)

    with (
        open_transport(ZenohSettings(mode="router", listen=(endpoint,))),
        open_transport(ZenohSettings(mode="client", connect=(endpoint,))) as bus,
        subscribe_positions(config, callback=on_position) as stream,
    ):
        bus.subscribe("space/demo/robots/*/position", lambda k, p: raw.append(json.loads(p)))
        bus.subscribe(fusion_status_key("demo"), lambda k, p: statuses.append(decode(p)))
        try:
            quiet = ("--config", str(config), "--log-level", "WARNING")
            procs["fusion"] = spawn(
                tmp_path / "fusion.log", "space.nodes.fusion", *quiet, "--realtime-priority", "5"
            )
            for camera in ("cam0", "cam2"):
                log = tmp_path / f"{camera}.log"
                procs[camera] = spawn(log, "space.nodes.camera", *quiet, "--camera", camera)
            assert enough.wait(60), logs()
            latest = latest_positions(config, timeout_s=2.0)
            watch.run(watch_args(config, count=2))
            lines = capsys.readouterr().out.splitlines()
            # Cameras are named missing after 2 s of silence: the two never started, and on a
            # loaded machine a running camera may be for a moment too, so wait for a status
            # that names exactly the two.
            absent = {"cam1", "cam3"}
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and not any(
                set(s.missing_cameras) == absent for s in statuses
            ):
                time.sleep(0.05)
            procs["fusion"].send_signal(signal.SIGTERM)
            code = procs["fusion"].wait(5)
        finally:
            for p in procs.values():
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            for p in procs.values():
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)
        assert code == 0, logs()
        assert stream.invalid == 0
    assert len(raw) >= 6
    for message in raw:
        jsonschema.validate(message, schema)
    # Positions are about the robots. The accuracy itself is the bench's and the tests above:
    # two wall-clock camera nodes rendering on a loaded machine give a few brackets per
    # second, so this asserts that tracks on the robots come out.
    errors_m = [nearest_robot_m(room, pos) for pos in received]
    assert min(errors_m) < 0.05, errors_m
    assert latest and all(p.robot == name for name, p in latest.items())
    assert len(lines) == 2 and all(json.loads(x)["schema"] == "space.position/1" for x in lines)
    assert statuses, "no fusion status heard"
    named = [s for s in statuses if set(s.missing_cameras) == {"cam1", "cam3"}]
    assert named, [s.missing_cameras for s in statuses]
    assert {"cam0", "cam2"} <= set(named[-1].cameras)


def test_a_real_time_priority_outside_0_to_99_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    from space.nodes.fusion import _cli

    assert _cli(["--config", str(tmp_path / "room.toml"), "--realtime-priority", "120"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["space fusion: --realtime-priority must be 0 to 99, got 120"]
