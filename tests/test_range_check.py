"""The check in use: each camera's radiometric ranges against the multi-camera geometry, as a
running median ratio (pure), in the fusion node's status on a LocalBus fed with synthetic
traffic where one camera reads 4 % long, and ``space calibrate check --live`` reading such a
status over loopback Zenoh."""

from __future__ import annotations

import dataclasses
import json
import math
import threading
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from cli_support import run_space

from space.apps.bench.ranges import scaled
from space.apps.bench.recorder import synthetic_traffic, write_synthetic_room
from space.calibration.live_check import verdicts
from space.config import ZenohSettings, dump_room, load_room
from space.fusion.range_check import RangeCheck
from space.fusion.step import camera_models
from space.messages import FusionStatus, decode, encode, fusion_status_key, schema_document
from space.nodes.fusion import FusionNode
from space.processes import free_port
from space.sources.clock import SimulatedClock
from space.transport import LocalBus, open_transport

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "deploy" / "room.example.toml"
LONG = "cam1"


def test_the_median_ratio_names_a_scaled_camera_and_forgets_old_samples() -> None:
    rng = np.random.default_rng(3)
    check = RangeCheck(window=200)
    for camera, scale in (("a", 1.03), ("b", 1.0), ("c", 1.0)):
        for _ in range(500):
            geometric = rng.uniform(2.0, 6.0)
            noisy = geometric * scale * math.exp(rng.normal(0.0, 0.01))
            check.add(camera, noisy, geometric)
    check.add("b", math.nan, 3.0)  # ignored
    check.add("b", 3.0, 0.0)  # ignored
    ratios = check.ratios()
    assert ratios["a"] == pytest.approx(1.03, abs=0.003)
    assert ratios["b"] == pytest.approx(1.0, abs=0.003)
    assert ratios["c"] == pytest.approx(1.0, abs=0.003)
    assert check.samples() == {"a": 500, "b": 500, "c": 500}

    drifted = RangeCheck(window=200)
    for _ in range(300):
        drifted.add("a", 1.10, 1.0)  # before a refit
    for _ in range(200):
        drifted.add("a", 1.00, 1.0)  # after: the window holds only these
    assert drifted.ratios()["a"] == pytest.approx(1.0)
    assert drifted.samples()["a"] == 500
    with pytest.raises(ValueError):
        RangeCheck(window=0)


def _status(ratios: dict[str, float], samples: dict[str, int]) -> FusionStatus:
    return FusionStatus(
        room="demo",
        timestamp_ns=1,
        observations_per_s=0.0,
        positions_per_s=0.0,
        tracks=0,
        dropped={},
        cameras={},
        missing_cameras=(),
        range_ratios=ratios,
        range_samples=samples,
    )


def test_verdicts_say_ok_refit_or_too_few_samples() -> None:
    status = _status({"cam0": 1.004, "cam1": 1.031, "cam2": 0.97, "cam3": 1.0}, {
        "cam0": 200, "cam1": 200, "cam2": 200, "cam3": 5})  # fmt: skip
    found = {v.camera: v for v in verdicts(status, ["cam0", "cam1", "cam2", "cam3", "cam4"])}
    assert [found[c].state for c in sorted(found)] == ["ok", "refit", "refit", "few", "few"]
    assert "refit radiometry of cam1: ranges 3.1 % long" in found["cam1"].line()
    assert "ranges 3.0 % short" in found["cam2"].line()
    assert "too few samples" in found["cam4"].line()


def test_old_status_messages_without_ratios_still_decode() -> None:
    old = b"""{"schema": "space.fusion_status/1", "room": "demo", "timestamp_ns": 5,
    "observations_per_s": 1.0, "positions_per_s": 1.0, "tracks": 0, "dropped": {},
    "cameras": {}, "missing_cameras": []}"""
    status = decode(old, FusionStatus)
    assert status.range_ratios is None and status.range_samples is None
    assert verdicts(status, ["cam0"])[0].state == "few"


@pytest.fixture(scope="module")
def long_camera_status(tmp_path_factory: pytest.TempPathFactory) -> FusionStatus:
    """The status a fusion node publishes after 6 s of the example room's synthetic traffic
    in which cam1's ranges are 4 % long."""
    room = write_synthetic_room(load_room(EXAMPLE), tmp_path_factory.mktemp("range-check"))
    cameras = camera_models(room)
    bus, clock = LocalBus(), SimulatedClock(1000 * 10**9)
    node = FusionNode(room, cameras, clock=clock)
    node.start(bus)
    heard: list[bytes] = []
    bus.subscribe(fusion_status_key(room.room), lambda _k, p: heard.append(p))
    for key, obs, _ in synthetic_traffic(room, cameras, duration_s=6.0, seed=5):
        clock.sleep_until(obs.timestamp_ns)
        bus.publish(key, encode(scaled(obs, 1.04) if obs.camera == LONG else obs))
    node.publish_status()
    node.stop()
    assert heard, "no status published"
    jsonschema.validate(json.loads(heard[-1]), schema_document(FusionStatus))
    return decode(heard[-1], FusionStatus)


def test_the_fusion_status_gives_the_long_camera_its_ratio(long_camera_status) -> None:
    ratios, samples = long_camera_status.range_ratios, long_camera_status.range_samples
    assert set(ratios) == {"cam0", "cam1", "cam2", "cam3"}
    for camera, ratio in ratios.items():
        assert samples[camera] >= 100, camera
        assert ratio == pytest.approx(1.04 if camera == LONG else 1.0, abs=0.006), camera
    found = {v.camera: v.state for v in verdicts(long_camera_status, sorted(ratios))}
    assert found == {"cam0": "ok", "cam1": "refit", "cam2": "ok", "cam3": "ok"}


def test_calibrate_check_live_names_the_camera_and_exits_1_or_2_without_status(
    long_camera_status: FusionStatus, tmp_path: Path
) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    client = ZenohSettings(mode="client", connect=(endpoint,), connect_timeout_s=10.0)
    room = dataclasses.replace(load_room(EXAMPLE), zenoh=client)
    config = dump_room(room, tmp_path / "room.toml")
    key, payload = fusion_status_key(room.room), encode(long_camera_status)
    done = threading.Event()
    with (
        open_transport(ZenohSettings(mode="router", listen=(endpoint,))),
        open_transport(ZenohSettings(mode="client", connect=(endpoint,))) as publisher,
    ):
        silent = run_space("calibrate", "check", "--config", str(config), "--live",
                           "--timeout-s", "0.5")  # fmt: skip
        assert silent.returncode == 2
        assert silent.stdout == "" and len(silent.stderr.strip().splitlines()) == 1
        assert "no fusion status of room 'demo'" in silent.stderr
        bad = run_space("calibrate", "check", "--config", str(config), "--live",
                        "--tolerance", "-1")  # fmt: skip
        assert bad.returncode == 2 and "--tolerance" in bad.stderr

        def publish() -> None:  # the node publishes its status periodically
            while not done.wait(0.05):
                publisher.publish(key, payload)

        thread = threading.Thread(target=publish, daemon=True)
        thread.start()
        try:
            ran = run_space("calibrate", "check", "--config", str(config), "--live",
                            "--timeout-s", "20")  # fmt: skip
        finally:
            done.set()
            thread.join()
    assert ran.returncode == 1, ran.stderr
    lines = ran.stdout.strip().splitlines()
    assert len(lines) == 4
    assert any("refit radiometry of cam1: ranges 4." in line for line in lines)
    assert sum(line.endswith(": ok") for line in lines) == 3
