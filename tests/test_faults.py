"""Faults injected on purpose (``space bench faults``): the accounting of what was lost, the
garbage the nodes must survive and count, and (slow) a room of real processes on loopback that
comes back by itself from a camera node, the router and the fusion node killed, and a flood."""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import math
import os
import platform
import random
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from test_viz import columns

from space.apps.bench import faults_link
from space.apps.bench.faults import (
    ROOM_SCENARIOS,
    FaultOptions,
    garbage_keys,
    garbage_payloads,
    run_faults,
    sent_and_heard,
    wait_until,
)
from space.apps.bench.faults_load import (
    SYNTHETIC_START_S,
    LoadOptions,
    fill_file_system,
    run_load,
)
from space.apps.bench.recorder import synthetic_traffic, write_synthetic_room
from space.config import EXAMPLE_ROOM, load_room
from space.fusion.clock_offsets import ClockOffsets
from space.fusion.step import camera_models
from space.messages import MessageError, Position, decode, encode, observations_key
from space.nodes.fusion import QUEUE_SIZE, FusionNode
from space.nodes.fusion_snapshot import SnapshotError, read_snapshot
from space.nodes.inbox import MAX_INLINE_LOAD, Inbox
from space.nodes.recorder import FileWatch, Recorder
from space.sources.clock import SimulatedClock
from space.transport import LocalBus
from space.viz import Recording, Sinks, read_raw, scene_from_room
from space.viz.logger import BAD_KEEP_BYTES, BAD_SAMPLE_BURST, BadSample


def test_sent_counts_each_camera_run_by_its_sequence_numbers_and_gaps_are_lost() -> None:
    heard = [
        (0.5, "cam0", 7, 0, 1),  # before the window: the run's next number is 8
        (1.0, "cam0", 9, 0, 1),  # 8 never heard
        (1.1, "cam0", 10, 0, 1),
        (2.0, "cam0", 0, 0, 1),  # restarted: counts from 0 again
        (2.1, "cam0", 2, 0, 1),  # 1 never heard
        (1.5, "cam2", 40, 0, 1),
        (1.6, "cam2", 41, 0, 1),
        (9.0, "cam2", 50, 0, 1),  # after the window
    ]
    sent, inside = sent_and_heard(heard, 1.0, 5.0)
    assert sent == 3 + 3 + 2 and len(inside) == 6


def test_a_per_frame_camera_counts_every_frame_of_a_bracket_and_a_restart_by_its_frames() -> None:
    heard = [
        (0.9, "cam1", 3, 3, 4),  # before the window: the run's next is bracket 4, frame 0
        (1.0, "cam1", 4, 1, 4),  # frame 0 of bracket 4 never heard
        (1.1, "cam1", 4, 2, 4),
        (1.2, "cam1", 4, 3, 4),
        (1.3, "cam1", 5, 1, 4),  # frame 0 of bracket 5 never heard
        (2.0, "cam1", 0, 0, 4),  # restarted: bracket 0 again, a new run
        (2.1, "cam1", 0, 1, 4),
        (2.2, "cam1", 0, 3, 4),  # frame 2 never heard
    ]
    sent, inside = sent_and_heard(heard, 1.0, 5.0)
    assert sent == 6 + 4 and len(inside) == 7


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


def test_the_recorder_counts_every_garbage_message_by_reason_and_keeps_a_bounded_sample(
    synthetic_room, tmp_path: Path
) -> None:
    room = synthetic_room
    bus = LocalBus()
    rrd = tmp_path / "garbage.rrd"
    recording = Recording(scene_from_room(room), Sinks(rrd=rrd))
    # a queue that holds all of it: what a full one drops is another test's
    recorder = Recorder(room, recording, queue_size=10_000, queue_bytes=1 << 30)
    recorder.start(bus)
    payloads = garbage_payloads(random.Random(3))
    keys = garbage_keys(room)
    sent = []
    for _ in range(200):
        for key in keys:
            payload = next(payloads)[1]
            sent.append((key, payload))
            bus.publish(key, payload)
    bus.publish(keys[0], b"x" * 5_000_000)  # never queued whole: its head, as too_large
    sent.append((keys[0], b"x" * 5_000_000))
    stats = recorder.stop()
    recording.close(finalise=True)
    assert stats.received == len(sent) and stats.bad == len(sent) and stats.dropped == 0
    assert sum(stats.bad_reasons.values()) == len(sent) and stats.bad_reasons["too_large"] == 1
    assert {"malformed_json", "invalid_field", "non_finite"} <= set(stats.bad_reasons)
    # the sample: the first BAD_SAMPLE_BURST as they came, then a few a second (this loop
    # takes well under the seconds a few more would need; the bound holds however long)
    kept = read_raw(rrd)
    assert len(kept) == stats.bad_kept and BAD_SAMPLE_BURST <= len(kept) < len(sent)
    head = [(k, p[:BAD_KEEP_BYTES].decode("utf-8", "replace").encode()) for k, p in sent]
    assert [(m.key, m.payload) for m in kept][:BAD_SAMPLE_BURST] == head[:BAD_SAMPLE_BURST]
    lines = [row[0] for row in columns(rrd, "/logs/bad")["TextLog:text"]]
    summaries = [line for line in lines if "counted, not kept" in line]
    assert len(lines) == len(kept) + len(summaries) and summaries  # the rest said in lines
    unkept = sum(int(n) for line in summaries for n in re.findall(r"[a-z_]+ (\d+)[,)]", line))
    assert unkept == len(sent) - len(kept)


def test_the_bad_message_sample_is_a_token_bucket() -> None:
    sample = BadSample(burst=3, per_s=2.0)
    t = sample.at
    assert [sample.take(t) for _ in range(4)] == [True, True, True, False]
    assert sample.take(t + 0.4) is False and sample.take(t + 0.5) is True  # 2 a second
    assert [sample.take(t + 100.0) for _ in range(4)] == [True, True, True, False]  # burst cap


# ----------------------------------------------------------------------------- real processes


@pytest.mark.slow
def test_the_room_comes_back_by_itself_from_each_fault(room_calibration, tmp_path: Path) -> None:
    """One room, the scenarios in turn. Recovery is asserted as behaviour (it happened, within
    the scenario's own wait), its time is the bench's figure."""
    opts = FaultOptions(before_s=1.0, down_s=2.0, after_s=1.5, garbage_per_key=30,
                        scenarios=ROOM_SCENARIOS)  # fmt: skip
    report = run_faults(room_calibration, opts, workdir=tmp_path)
    by_name = {s["name"]: s for s in report["scenarios"]}
    assert list(by_name) == ["camera_killed", "router_killed", "fusion_killed", "garbage"]
    for name, s in by_name.items():
        assert s["survived"], (name, s["details"]["processes_alive"])
        assert s["recover_s"] is not None and s["recover_s"] >= 0, name
        assert 0 <= s["lost"] <= s["sent"], name
    for name in ("camera_killed", "router_killed", "fusion_killed"):  # a node restarted
        s = by_name[name]
        moments = [t for t in s["details"]["startup_s"].values() if t is not None]
        assert 0 < s["details"]["startup_s"]["up"] == min(moments), name  # up first, then
        assert s["recover_from_spawn_s"] == s["details"]["startup_s"]["first_position"], name
        assert s["recover_from_spawn_s"] >= s["recover_s"], name
    camera = by_name["camera_killed"]["details"]
    assert camera["startup_s"]["up"] <= camera["startup_s"]["first_observation"]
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


# ----------------------------------------------------------------------------- overload


def test_the_inbox_is_bounded_drops_the_oldest_first_and_keeps_the_order() -> None:
    gate = threading.Event()
    handled: list[int] = []
    dropped: list[int] = []

    def handle(item: int) -> None:
        gate.wait(10)
        handled.append(item)

    inbox = Inbox(3, handle, dropped.append)
    for item in range(10):
        inbox.put(item)  # the worker holds item 0 (or none) until the gate opens
    assert len(inbox) <= 3 and len(dropped) >= 6
    gate.set()
    inbox.close()
    assert handled == sorted(handled) and handled[-3:] == [7, 8, 9]
    assert sorted(handled + dropped) == list(range(10))
    assert inbox.idle()


def test_an_idle_inbox_handles_an_offered_item_here_and_a_busy_one_queues_it() -> None:
    gate = threading.Event()
    handled: list[tuple[int, str]] = []
    running = threading.Semaphore(1)  # never two items handled at once
    inbox = Inbox(8, lambda item: None, lambda item: None, min_gap_s=0.0,
                  max_inline_load=math.inf)  # fmt: skip

    def handle(item: int) -> None:
        assert running.acquire(blocking=False), "two items handled at once"
        try:
            if item == 0:
                gate.wait(10)
            handled.append((item, threading.current_thread().name))
        finally:
            running.release()

    inbox._handle = handle
    first = threading.Thread(target=inbox.offer, args=(0,), name="receiver")
    first.start()
    wait_until(lambda: not inbox.idle(), 10.0)
    for item in range(1, 6):
        inbox.offer(item)  # the node is busy: queued for the worker, which waits its turn
    assert len(inbox) == 5
    gate.set()
    first.join(10)
    wait_until(inbox.idle, 10.0)
    inbox.offer(6)  # idle again: handled here
    inbox.close()
    assert [item for item, _ in handled] == list(range(7))
    threads = [name for _, name in handled]
    assert threads[0] == "receiver" and threads[-1] == threading.current_thread().name
    assert set(threads[1:6]) == {"inbox"} and inbox.handled_by_callers == 2


def test_an_item_offered_at_once_after_the_callers_previous_one_goes_to_the_worker() -> None:
    """It was waiting in the network while the caller handled the one before: a backlog,
    which the worker drains while the caller goes on hearing."""
    threads: list[str] = []
    dropped: list[int] = []
    inbox = Inbox(8, lambda item: threads.append(threading.current_thread().name), dropped.append,
                  name="worker", min_gap_s=60.0)  # fmt: skip
    inbox.offer(0)
    inbox.offer(1)
    wait_until(inbox.idle, 10.0)
    inbox.close()
    inbox.offer(2)  # closed: dropped, told
    assert threads == [threading.current_thread().name, "worker"] and dropped == [2]


def _spin(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def test_a_loaded_inbox_stops_handling_on_the_caller_so_its_backlog_is_bounded_and_counted():
    """Items handled in 5 ms come 0.2 ms apart once the caller is free: a caller that kept
    handling them would hear each only after the one before (a backlog in the network,
    uncounted); once the inbox's load shows it, they are queued and the overflow dropped."""
    threads: list[str] = []
    dropped: list[int] = []
    handled: list[int] = []

    def handle(item: int) -> None:
        time.sleep(0.005)
        handled.append(item)
        threads.append(threading.current_thread().name)

    inbox = Inbox(4, handle, dropped.append, name="worker")  # the node's gap and load bound
    for item in range(100):
        _spin(0.0002)  # a slow network thread: never at once after the previous item
        inbox.offer(item)
    inbox.close()
    # about 1.5 load windows (75 ms, some 15 items) go by before the load passes the bound
    assert 1 <= inbox.handled_by_callers <= 40 and "worker" in threads
    assert dropped and handled == sorted(handled) and sorted(handled + dropped) == list(range(100))


def test_a_lightly_loaded_inbox_handles_every_item_on_the_caller() -> None:
    threads: list[str] = []
    inbox = Inbox(4, lambda item: (_spin(0.0005), threads.append(threading.current_thread().name)),
                  lambda item: None, name="worker")  # fmt: skip
    for item in range(20):
        time.sleep(0.005)
        inbox.offer(item)
    assert inbox.load < MAX_INLINE_LOAD
    inbox.close()
    assert inbox.handled_by_callers == 20 and "worker" not in threads


def test_the_status_load_field_states_the_inbox_window_and_bound_it_uses() -> None:
    # The messages layer cannot import the node's constants, so its text repeats them.
    from space.messages import FusionStatus
    from space.nodes.inbox import LOAD_WINDOW_S

    text = FusionStatus._docs["load"]  # the shipped schema is generated from it (test_messages)
    assert f"exp(-age / {LOAD_WINDOW_S * 1e3:g} ms)" in text
    assert f"Above {MAX_INLINE_LOAD:g} every observation" in text


@pytest.mark.parametrize("max_wait_s", [60.0, 0.0])
def test_an_overloaded_fusion_node_drops_the_oldest_as_overload_and_says_so_in_status(
    synthetic_room, max_wait_s: float
) -> None:
    """The node is held fusing one observation (heard while idle, so fused on the thread
    that heard it) while observations come on another: the queue stays bounded, what no
    longer fits is counted, and the rest is fused in order once it goes on; those that waited
    longer than the node's bound are dropped too."""
    room = synthetic_room
    cameras = camera_models(room)
    traffic = list(synthetic_traffic(room, cameras, duration_s=2.0, seed=3))
    clock = SimulatedClock(traffic[0][1].timestamp_ns)
    gate = threading.Event()
    node = FusionNode(room, cameras, clock=clock, queue_size=8, max_queue_wait_s=max_wait_s)
    fuse = node.fuse

    def held(key: str, payload: bytes, now_ns: int) -> None:
        gate.wait(10)
        fuse(key, payload, now_ns)

    node.fuse = held  # type: ignore[method-assign]
    bus = LocalBus()
    node.start(bus)
    (key, obs, _), rest = traffic[0], traffic[1:40]
    clock.sleep_until(obs.timestamp_ns)
    first = threading.Thread(target=bus.publish, args=(key, encode(obs)))
    first.start()  # held in the node, on this thread
    wait_until(lambda: not node.idle(), 10.0)
    for key, obs, _ in rest:
        clock.sleep_until(obs.timestamp_ns)
        bus.publish(key, encode(obs))
    status = node.status()
    assert status.queued == 8 and status.dropped["overload"] >= 40 - 8 - 1
    clock.sleep_until(clock.now_ns() + 10**9)  # those queued wait a second of the node's clock
    gate.set()
    first.join(10)
    wait_until(node.idle, 30.0)
    node.stop()
    assert node.stats.observations + node.stats.dropped["overload"] == 40
    assert node.status().queued == 0
    assert 0.0 < node.status().load <= 1.0
    if max_wait_s:
        assert node.stats.observations >= 8
    else:  # all but the one held waited too long
        assert node.stats.observations <= 1


# ----------------------------------------------------------------------------- clock offsets


def test_a_camera_clock_ahead_or_behind_is_estimated_against_the_others() -> None:
    for cameras in (("a", "b"), ("a", "b", "c", "d")):
        for offset_ns in (500_000_000, -500_000_000):
            est = ClockOffsets()
            for i in range(40):
                t = 10**12 + i * 40_000_000
                for j, cam in enumerate(cameras):
                    latency = 5_000_000 + 1_000_000 * j + (i % 3) * 2_000_000
                    stamp = t + (offset_ns if cam == "a" else 0)
                    est.add(cam, t + latency, stamp)
            offsets = est.offsets_s(10**12 + 40 * 40_000_000)
            assert offsets["a"] == pytest.approx(offset_ns / 1e9, abs=0.01), (cameras, offset_ns)
            assert all(abs(o) < 0.01 for c, o in offsets.items() if c != "a")


def test_the_same_capture_counts_once_and_a_camera_long_silent_is_left_out() -> None:
    est = ClockOffsets(min_samples=2, stale_ns=1_000_000_000)
    for i in range(4):
        est.add("a", 10 + i, 0)  # one capture heard four times
    assert est.offset_s("a", 20) is None  # one sample, not four
    est.add("a", 100, 90)
    est.add("b", 5_000_000_000 + 100, 5_000_000_000 - 400_000_000)
    est.add("b", 5_000_000_000 + 200, 5_000_000_000 - 399_999_900)
    # "a" was last heard 5 s ago: "b" is its own reference, nothing is off
    assert est.offset_s("b", 5_000_000_200) == 0.0


def test_a_camera_clock_half_a_second_ahead_is_reported_and_its_observations_dropped(
    synthetic_room,
) -> None:
    room = synthetic_room
    cameras = camera_models(room)
    traffic = list(synthetic_traffic(room, cameras, duration_s=6.0, seed=4))
    clock = SimulatedClock(traffic[0][1].timestamp_ns)
    node = FusionNode(room, cameras, clock=clock)
    bus = LocalBus()
    node.start(bus)
    positions: list[Position] = []
    bus.subscribe("space/demo/robots/*/position", lambda k, p: positions.append(decode(p)))
    off = room.cameras[0].id
    for key, obs, _ in traffic:
        clock.sleep_until(obs.timestamp_ns + 3_000_000)  # 3 ms latency
        if obs.camera == off:
            obs = dataclasses.replace(obs, timestamp_ns=obs.timestamp_ns + 500_000_000)
        bus.publish(key, encode(obs))
    status = node.status()
    node.stop()
    assert status.clock_offsets_s[off] == pytest.approx(0.5, abs=0.01)
    assert all(abs(o) < 0.01 for c, o in status.clock_offsets_s.items() if c != off)
    sent_by_it = sum(1 for _, obs, _ in traffic if obs.camera == off)
    assert status.dropped["clock_offset"] >= sent_by_it - 8  # all but the first few
    late = positions[len(positions) // 2 :]
    assert late and all(off not in p.cameras for p in late)
    assert all(position_error_synthetic(room, p) < 0.01 for p in late if p.identity_bound)


def position_error_synthetic(room, pos: Position) -> float:
    t_s = pos.timestamp_ns / 1e9 - SYNTHETIC_START_S
    robot = next(r for r in room.robots if r.id == pos.robot)
    return math.dist(pos.position_m, robot.position_m(t_s))


@pytest.mark.slow
def test_overload_a_clock_offset_and_a_full_disk_over_real_processes(tmp_path: Path) -> None:
    """The bench's synthetic scenarios, short: the node lives, counts what it drops as
    overload, names the camera whose clock is off and fuses it again once it is right; the
    recorder says once that its disk is full, writes again when it is not, its file valid."""
    opts = LoadOptions(baseline_s=3.0, overload_s=4.0, after_s=3.0, fault_s=4.0)
    names = ("overload", "clock_offset", "recorder_disk_full")
    results = {r.name: r for r in run_load(names, opts, tmp_path)}
    over, offset, disk = results["overload"], results["clock_offset"], results["recorder_disk_full"]
    assert over.survived and offset.survived
    assert over.details["latency_ms_overload"]["n"] > 0
    assert over.details["max_queued"] <= QUEUE_SIZE
    refused = set(over.details["fusion_dropped"]) & {"repeated_frame", "out_of_order"}
    assert not refused  # distinct observations, each after the camera's last
    assert offset.details["estimated_offset_s"] == pytest.approx(0.5, abs=0.05)
    assert offset.details["fusion_dropped"].get("clock_offset", 0) > 0
    assert offset.recover_s is not None
    last = over.details["last_lines"]
    assert all("exit status 0" in line for line in last.values()), last
    if "skipped" not in disk.details:  # needs root and mount
        assert disk.survived and disk.details["file_valid"], (
            f"{disk.details['last_line']}: {disk.details}"
        )
        assert disk.details["lines_saying_so"] == 1 and disk.details["lines_writing_again"] == 1
        kept = disk.details["messages_kept"]
        assert disk.recover_s is not None and kept["before"] > 0 and kept["after"] > 0, kept


# ----------------------------------------------------------------------------- disk full


@contextlib.contextmanager
def small_disk(folder: Path, size: str = "8m"):
    """A tmpfs of ``size`` mounted on ``folder`` (root only), unmounted after."""
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("a small tmpfs needs root and mount")
    folder.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size},mode=0700", "tmpfs",
                           str(folder)], capture_output=True, text=True)  # fmt: skip
    if done.returncode:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield folder
    finally:
        subprocess.run(["umount", "-l", str(folder)], check=False)


def test_a_full_disk_leaves_the_file_valid_says_so_once_and_writing_goes_on_after(
    synthetic_room, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    room = synthetic_room
    traffic = [(k, encode(o)) for k, o, _ in synthetic_traffic(
        room, camera_models(room), duration_s=1.2, seed=6)]  # fmt: skip
    with small_disk(tmp_path / "disk") as disk:
        rrd = disk / "full.rrd"
        recording = Recording(scene_from_room(room), Sinks(rrd=rrd))
        recorder = Recorder(room, recording)
        watch = FileWatch(recording, recorder.stats)
        bus = LocalBus()
        recorder.start(bus)
        parts = [traffic[:40], traffic[40:80], traffic[80:]]

        def log_part(part, sent: list) -> None:
            for key, payload in part:
                bus.publish(key, payload)
                sent.append(key)
            assert wait_until(lambda: recorder.stats.received == len(sent), 30.0)
            assert wait_until(lambda: recorder.logger.columns.rows == 0, 30.0)  # batch sent
            recording.flush()
            watch.check()

        sent: list[str] = []
        log_part(parts[0], sent)
        assert recording.file.problem is None
        written = rrd.stat().st_size
        filler = fill_file_system(disk)
        log_part(parts[1], sent)
        assert recording.file.problem is not None and recorder.stats.disk_full == 1
        assert rrd.stat().st_size == written  # cut back to what was whole
        assert read_raw(rrd)  # valid, with what was written before
        recording.flush()
        watch.check()  # still stuck: nothing more said
        filler.unlink()
        log_part(parts[2], sent)
        assert recording.file.problem is None and recording.file.unwritten_bytes == 0
        recorder.stop()
        recording.close(finalise=True)
        kept = read_raw(rrd)
    lines = [line for line in capsys.readouterr().err.splitlines() if "space record" in line]
    assert len(lines) == 2 and "cannot write" in lines[0] and "writing again" in lines[1]
    assert sorted(m.key for m in kept) == sorted(sent)  # nothing lost


def test_past_its_bound_what_waits_for_room_is_dropped_and_counted(tmp_path: Path) -> None:
    with small_disk(tmp_path / "disk", "1m") as disk:
        from space.viz.writer import RrdAppender, stream_messages

        appender = RrdAppender(disk / "a.rrd", pending_bytes=200_000)
        head = _rrd_stream()
        appender.write(head)
        filler = fill_file_system(disk)
        size = (disk / "a.rrd").stat().st_size
        body = b"".join(stream_messages(head))
        for _ in range(1 + 200_000 // max(1, len(body))):
            appender.write(head)
        assert appender.problem is not None and appender.unwritten_bytes <= 200_000
        assert appender.dropped_bytes > 0 and (disk / "a.rrd").stat().st_size == size
        filler.unlink()
        appender.retry()
        assert appender.problem is None and appender.unwritten_bytes == 0
        appender.close()


def _rrd_stream() -> bytes:
    """One complete RRD stream from the SDK (a few points)."""
    import numpy as np
    import rerun as rr

    stream = rr.RecordingStream("space-test")
    out = rr.binary_stream(stream)
    rr.log("points", rr.Points3D(np.random.default_rng(0).random((2000, 3))), recording=stream)
    stream.flush()
    return out.read(flush=True)


# ----------------------------------------------------------------------------- a camera's link


@pytest.mark.slow
def test_a_camera_link_slowed_then_cut_leaves_the_room_running_and_the_camera_comes_back(
    tmp_path: Path,
) -> None:
    reason = faults_link.why_not()
    if reason is not None:
        pytest.skip(reason)
    opts = faults_link.LinkOptions(baseline_s=4.0, degraded_s=5.0, cut_s=3.0, after_s=8.0)
    result = faults_link.link_degraded(tmp_path, opts)
    d = result.details
    assert result.survived, d["processes_alive"]
    assert d["positions_of_others_while_cut"] > 0 and d["positions_with_it_while_cut"] == 0
    assert d["named_missing_while_cut"]
    dropped = {**d["dropped_degraded"], **d["dropped_cut"]}
    # what waited in the camera's socket comes at once when the link is back: overload
    assert set(dropped) <= {"late", "stale_timestamp", "clock_offset", "overload"} and dropped
    assert result.recover_s is not None  # it came back by itself
    assert all("exit status 0" in line for line in d["last_lines"].values()), d["last_lines"]
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert "sp15-" not in listed  # the namespaces are removed


# ----------------------------------------------------------------------------- identity snapshot


def _feed(node: FusionNode, bus: LocalBus, clock: SimulatedClock, traffic) -> list[Position]:
    out: list[Position] = []
    handle = bus.subscribe("space/demo/robots/*/position", lambda k, p: out.append(decode(p)))
    for key, obs, _ in traffic:
        clock.sleep_until(obs.timestamp_ns)
        bus.publish(key, encode(obs))
    handle.close()
    return out


def _restart(room, tmp_path: Path, gap_s: float, edit=None):
    """Run a fusion node with a snapshot over 6 s of traffic, stop it, restart it ``gap_s``
    later (what the cameras sent meanwhile is gone) with the snapshot, ``edit``ed if given,
    and run it over the rest: (robots bound before, positions after, the restarted node)."""
    cameras = camera_models(room)
    traffic = list(synthetic_traffic(room, cameras, duration_s=12.0 + gap_s, seed=8))
    half = next(
        i for i, t in enumerate(traffic) if t[1].timestamp_ns > traffic[0][1].timestamp_ns + 6e9
    )
    snapshot = tmp_path / "identities.json"
    clock = SimulatedClock(traffic[0][1].timestamp_ns)
    first, bus = FusionNode(room, cameras, clock=clock, snapshot=snapshot), LocalBus()
    first.start(bus)
    before = _feed(first, bus, clock, traffic[:half])
    first.save_snapshot()
    first.stop()
    if edit is not None:
        snapshot.write_text(json.dumps(edit(json.loads(snapshot.read_text()))), encoding="utf-8")
    rest = [t for t in traffic[half:] if t[1].timestamp_ns > clock.now_ns() + gap_s * 1e9]
    clock.sleep_until(rest[0][1].timestamp_ns - 1)
    second, bus = FusionNode(room, cameras, clock=clock, snapshot=snapshot), LocalBus()
    assert second.restorer is not None and second.restorer.active
    second.start(bus)
    after = _feed(second, bus, clock, rest)
    second.stop()
    return {p.robot for p in before if p.identity_bound}, after, second


def _first_of_each_track(positions: list[Position]) -> list[Position]:
    first: dict[int, Position] = {}
    for p in positions:
        first.setdefault(p.track, p)
    return list(first.values())


def test_a_restarted_fusion_node_binds_its_tracks_at_once_from_its_snapshot(
    synthetic_room, tmp_path: Path
) -> None:
    room = synthetic_room
    bound_before, after, second = _restart(room, tmp_path, 0.5)
    assert bound_before == {r.id for r in room.robots}
    robots = {p.robot for p in _first_of_each_track(after) if p.identity_bound}
    assert robots == bound_before  # each robot's track bound from its first position
    assert sum(not p.identity_bound for p in after) <= 0.01 * len(after)  # a stray track
    assert sorted(second.restorer.restored) == sorted(bound_before)
    assert all(position_error_synthetic(room, p) < 0.05 for p in after if p.identity_bound)


def test_a_snapshot_never_binds_a_track_two_remembered_robots_could_be(
    synthetic_room, tmp_path: Path
) -> None:
    """Robots remembered close together, or a gap long enough for any robot to be anywhere:
    those tracks are left to the identity codes, and no position is ever another robot's."""
    room = synthetic_room

    def together(data: dict) -> dict:  # alpha and bravo remembered at their midpoint
        a, b = data["robots"]["alpha"], data["robots"]["bravo"]
        middle = [(x + y) / 2 for x, y in zip(a["position_m"], b["position_m"], strict=True)]
        for entry in (a, b):
            entry["position_m"], entry["velocity_m_s"] = middle, [0.0, 0.0, 0.0]
        return data

    _, after, second = _restart(room, tmp_path, 0.5, together)
    assert second.restorer.restored == ["charlie"]
    firsts = {p.robot for p in _first_of_each_track(after) if p.identity_bound}
    assert firsts == {"charlie"}  # alpha's and bravo's tracks waited for their codes
    assert {p.robot for p in after if p.identity_bound} == {"alpha", "bravo", "charlie"}
    assert all(position_error_synthetic(room, p) < 0.05 for p in after if p.identity_bound)

    (tmp_path / "long").mkdir()
    _, after, second = _restart(room, tmp_path / "long", 6.0)
    assert second.restorer.restored == []
    assert {p.robot for p in after if p.identity_bound} == {"alpha", "bravo", "charlie"}
    assert all(position_error_synthetic(room, p) < 0.05 for p in after if p.identity_bound)


def test_a_fresh_node_without_a_snapshot_names_its_tracks_until_it_reads_the_codes(
    synthetic_room,
) -> None:
    room = synthetic_room
    cameras = camera_models(room)
    traffic = list(synthetic_traffic(room, cameras, duration_s=3.0, seed=8))
    clock = SimulatedClock(traffic[0][1].timestamp_ns)
    node, bus = FusionNode(room, cameras, clock=clock), LocalBus()
    node.start(bus)
    positions = _feed(node, bus, clock, traffic)
    assert positions and not positions[0].identity_bound  # the baseline the snapshot beats


def _snapshot_text(room: str = "demo", age_s: float = 1.0, **robot) -> dict:
    now = 10**18
    entry = {"position_m": [1.0, 2.0, 0.3], "timestamp_ns": now - 2 * 10**9, **robot}
    return {"schema": "space.fusion_snapshot/1", "room": room,
            "written_ns": now - round(age_s * 1e9), "robots": {"alpha": entry}}  # fmt: skip


def test_a_snapshot_written_without_velocities_is_read_with_none(
    synthetic_room, tmp_path: Path
) -> None:
    path = tmp_path / "old.json"
    path.write_text(json.dumps(_snapshot_text()), encoding="utf-8")
    alpha = read_snapshot(path, synthetic_room, 10**18)["alpha"]
    assert alpha.velocity_m_s == (0.0, 0.0, 0.0) and alpha.position_m == (1.0, 2.0, 0.3)
    assert alpha.predicted_m(alpha.timestamp_ns + 10**9) == alpha.position_m


@pytest.mark.parametrize(
    ("data", "says"),
    [
        (_snapshot_text(age_s=30.0), "stale"),
        (_snapshot_text(age_s=-5.0), "stale"),
        (_snapshot_text(room="other"), "of room 'other'"),
        (
            {**_snapshot_text(), "schema": "space.fusion_snapshot/9"},
            "not a space.fusion_snapshot/1",
        ),
        ({**_snapshot_text(), "robots": {"zulu": {}}}, "robots.zulu: no such robot"),
        (_snapshot_text(position_m=[1.0, "x", 0.0]), "position_m: must be 3 finite numbers"),
        (_snapshot_text(velocity_m_s=[0.1, 0.2]), "velocity_m_s: must be 3 finite numbers"),
        (_snapshot_text(timestamp_ns=10**19), "timestamp_ns"),
        ("not json at all", "not JSON"),
    ],
)
def test_a_stale_or_malformed_snapshot_is_refused_in_one_line_naming_the_file(
    synthetic_room, tmp_path: Path, data, says: str
) -> None:
    path = tmp_path / "identities.json"
    path.write_text(data if isinstance(data, str) else json.dumps(data), encoding="utf-8")
    with pytest.raises(SnapshotError) as caught:
        read_snapshot(path, synthetic_room, 10**18)
    message = str(caught.value)
    assert str(path) in message and says in message and "\n" not in message


def test_a_node_refuses_a_stale_snapshot_and_decodes_as_usual(
    synthetic_room, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "identities.json"
    path.write_text(json.dumps(_snapshot_text(age_s=60.0)), encoding="utf-8")
    node = FusionNode(synthetic_room, camera_models(synthetic_room),
                      clock=SimulatedClock(10**18), snapshot=path)  # fmt: skip
    assert node.restorer is None
    assert any("identity snapshot refused" in r.getMessage() and "stale" in r.getMessage()
               for r in caplog.records)  # fmt: skip


# ----------------------------------------------------------------------------- memory


_TRIMS = """
from space.nodes import heap
trimmer = heap.Trimmer(threshold_mb=32.0, again_s=0.0)
assert not trimmer.maybe_trim()  # nothing grew
block = bytearray(64 * 1024 * 1024)
block[::4096] = b"\\1" * len(block[::4096])  # touched: resident
assert trimmer.maybe_trim() and trimmer.trims == 1  # grew 64 MB past the mark
del block
assert trimmer.maybe_trim() and trimmer.trims == 2  # its follow-up (again_s after)
assert not trimmer.maybe_trim()  # the mark moved: not again until it grows again
"""


def test_the_heap_is_trimmed_only_once_memory_grew_past_the_threshold() -> None:
    # In a process of its own: the suite's process has other threads allocating and freeing.
    run = subprocess.run([sys.executable, "-c", _TRIMS], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr


_AFTER_A_LARGE_BLOCK = """
import sys
from space.nodes import heap
if sys.argv[1] == "fixed":
    assert heap.fix_mmap_threshold()
big = bytearray(4 << 20); big[::4096] = b"1" * len(big[::4096]); del big
before = heap.resident_bytes()
blocks, kept = [], []
for _ in range(40):  # 300 kB payloads, each followed by a small allocation that stays
    block = bytearray(300 << 10); block[::4096] = b"1" * len(block[::4096]); blocks.append(block)
    kept.append(bytearray(2000))
del blocks
print((heap.resident_bytes() - before) / 2**20)
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt is glibc's")
def test_with_the_threshold_fixed_freed_payloads_leave_the_heap_after_a_large_one() -> None:
    """glibc raises its mmap threshold to a freed 4 MB block's size, after which 12 MB of
    300 kB payloads stay resident once freed; with the threshold fixed they are given back."""

    def kept_mb(mode: str) -> float:
        run = subprocess.run([sys.executable, "-c", _AFTER_A_LARGE_BLOCK, mode],
                             capture_output=True, text=True, check=True)  # fmt: skip
        return float(run.stdout)

    assert kept_mb("default") > 8.0
    assert kept_mb("fixed") < 2.0


def test_zenoh_sessions_map_no_shared_memory_pool() -> None:
    from space.config import ZenohSettings
    from space.transport import zenoh_config

    conf = zenoh_config(ZenohSettings(mode="client", connect=("tcp/127.0.0.1:7447",)))
    assert json.loads(conf.get_json("transport/shared_memory/enabled")) is False
