"""Faults injected on purpose (``space bench faults``): the accounting of what was lost, the
garbage the nodes must survive and count, and (slow) a room of real processes on loopback that
comes back by itself from a camera node, the router and the fusion node killed, and a flood."""

from __future__ import annotations

import itertools
import random
from pathlib import Path

import pytest

from space.apps.bench.faults import (
    FaultOptions,
    garbage_keys,
    garbage_payloads,
    run_faults,
    sent_and_heard,
)
from space.apps.bench.recorder import write_synthetic_room
from space.config import EXAMPLE_ROOM, load_room
from space.fusion.step import camera_models
from space.messages import MessageError, decode, observations_key
from space.nodes.fusion import FusionNode
from space.nodes.recorder import Recorder
from space.transport import LocalBus
from space.viz import Recording, Sinks, read_raw, scene_from_room
from space.viz.logger import BAD_KEEP_BYTES


def test_sent_counts_each_camera_run_by_its_sequence_numbers_and_gaps_are_lost() -> None:
    heard = [
        (0.5, "cam0", 7, 0),  # before the window: the run's next number is 8
        (1.0, "cam0", 9, 0),  # 8 never heard
        (1.1, "cam0", 10, 0),
        (2.0, "cam0", 0, 0),  # restarted: counts from 0 again
        (2.1, "cam0", 2, 0),  # 1 never heard
        (1.5, "cam2", 40, 0),
        (1.6, "cam2", 41, 0),
        (9.0, "cam2", 50, 0),  # after the window
    ]
    sent, inside = sent_and_heard(heard, 1.0, 5.0)
    assert sent == 3 + 3 + 2 and len(inside) == 6


def test_every_kind_of_garbage_is_refused_by_the_decoder() -> None:
    kinds = {}
    for kind, payload in itertools.islice(garbage_payloads(random.Random(1)), 2000):
        kinds[kind] = kinds.get(kind, 0) + 1
        with pytest.raises(MessageError):
            decode(payload)
    assert set(kinds) == {"random_bytes", "truncated_json", "wrong_types", "non_finite",
                          "huge_array", "deep_nesting", "several_mb"}  # fmt: skip


@pytest.fixture(scope="module")
def synthetic_room(tmp_path_factory: pytest.TempPathFactory):
    return write_synthetic_room(load_room(EXAMPLE_ROOM), tmp_path_factory.mktemp("faults"))


def test_the_fusion_node_counts_every_garbage_message_by_its_reason(synthetic_room) -> None:
    room = synthetic_room
    bus = LocalBus()
    node = FusionNode(room, camera_models(room))
    node.start(bus)
    keys = [observations_key(room.room, c.id) for c in room.cameras]
    payloads = garbage_payloads(random.Random(2))
    sent = 0
    for _ in range(1500):
        for key in keys:
            bus.publish(key, next(payloads)[1])
            sent += 1
    node.stop()
    assert sum(node.stats.dropped.values()) == sent and bus.callback_errors == 0
    assert {"too_large", "malformed_json", "invalid_field", "non_finite"} <= set(node.stats.dropped)
    assert node.status().dropped == node.stats.dropped


def test_the_recorder_keeps_the_head_of_each_garbage_message_and_counts_it(
    synthetic_room, tmp_path: Path
) -> None:
    room = synthetic_room
    bus = LocalBus()
    rrd = tmp_path / "garbage.rrd"
    recording = Recording(scene_from_room(room), Sinks(rrd=rrd))
    recorder = Recorder(room, recording)
    recorder.start(bus)
    payloads = garbage_payloads(random.Random(3))
    keys = garbage_keys(room)
    sent = []
    for _ in range(200):
        for key in keys:
            payload = next(payloads)[1]
            sent.append((key, payload))
            bus.publish(key, payload)
    bus.publish(keys[0], b"x" * 5_000_000)
    sent.append((keys[0], b"x" * 5_000_000))
    stats = recorder.stop()
    recording.close(finalise=True)
    assert stats.received == len(sent) and stats.bad == len(sent) and stats.dropped == 0
    kept = read_raw(rrd)
    head = [(k, p[:BAD_KEEP_BYTES].decode("utf-8", "replace").encode()) for k, p in sent]
    assert [(m.key, m.payload) for m in kept] == head  # kept as text, as every raw message


# ----------------------------------------------------------------------------- real processes


@pytest.mark.slow
def test_the_room_comes_back_by_itself_from_each_fault(room_calibration, tmp_path: Path) -> None:
    """One room, the scenarios in turn. Recovery is asserted as behaviour (it happened, within
    the scenario's own wait), its time is the bench's figure."""
    opts = FaultOptions(before_s=1.0, down_s=2.0, after_s=1.5, garbage_per_key=30)
    report = run_faults(room_calibration, opts, workdir=tmp_path)
    by_name = {s["name"]: s for s in report["scenarios"]}
    assert list(by_name) == ["camera_killed", "router_killed", "fusion_killed", "garbage"]
    for name, s in by_name.items():
        assert s["survived"], (name, s["details"]["processes_alive"])
        assert s["recover_s"] is not None and s["recover_s"] >= 0, name
        assert 0 <= s["lost"] <= s["sent"], name
    camera = by_name["camera_killed"]["details"]
    assert camera["missing_in_status_after_s"] is not None  # named missing, then back
    fusion = by_name["fusion_killed"]
    assert fusion["details"]["query_answered_after_s"] is not None
    assert fusion["lost"] > 0  # what the cameras published while no fusion node ran
    assert by_name["router_killed"]["lost"] > 0  # published while no router ran
    flood = by_name["garbage"]["details"]
    assert 0 < flood["fusion_dropped_total"] <= flood["garbage_to_fusion"] + 10
    assert flood["garbage_sent"] == 30 * flood["keys"]
    recording = report["recording"]
    assert recording["valid"] and recording["messages"]["position"] > 0
    # the recorder kept the room before and after the router was down: the gap is in it
    assert recording["largest_observation_gap_s"] >= opts.down_s
    assert all("exit status 0" in line for line in report["last_lines"].values()), report


def test_the_recorder_queue_is_bounded_in_bytes_and_counts_what_it_drops(
    synthetic_room, tmp_path: Path
) -> None:
    recording = Recording(scene_from_room(synthetic_room), Sinks(rrd=tmp_path / "b.rrd"))
    recorder = Recorder(synthetic_room, recording, queue_bytes=1_000_000)
    key = garbage_keys(synthetic_room)[0]
    for _ in range(10):  # nothing drains the queue: the worker is not started
        recorder._on_sample(key, b"x" * 300_000)
    assert recorder.stats.dropped == 7 and recorder._queue.qsize() == 3
    recording.close()
