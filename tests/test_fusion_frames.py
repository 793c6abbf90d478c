"""Fusion of per-frame observations: which of a camera's messages are applied (frames twice,
out of order, a camera switching between per-frame and bracket messages), and the fusion node
counting what it refuses."""

from __future__ import annotations

import dataclasses

import pytest

from space.fusion.step import ORDER_REASONS, CameraOrder
from space.messages import MessageError, Observation

FRAME_NS = (1_000_000, 16_500_000, 36_000_000, 56_500_000)  # mid-exposures of one bracket
EXPOSURES_S = (0.002, 0.009, 0.010, 0.011)
BRACKET_NS = 100_000_000


def frame(index: int, bracket: int = 0, camera: str = "cam0") -> Observation:
    t = bracket * BRACKET_NS + FRAME_NS[index] + 10**9
    half = round(EXPOSURES_S[index] * 5e8)
    return Observation(
        room="demo", camera=camera, sequence=bracket, timestamp_ns=t,
        reference_exposure_s=0.002, exposures_s=EXPOSURES_S[1:], adapted=False, spots=(),
        span_ns=2 * half, frame_index=index, frame_count=4,
        frame_exposure_s=EXPOSURES_S[index], span_start_ns=t - half,
    )  # fmt: skip


def whole(bracket: int, camera: str = "cam0") -> Observation:
    start = bracket * BRACKET_NS + 10**9
    return Observation(
        room="demo", camera=camera, sequence=bracket, timestamp_ns=start + 36_000_000,
        reference_exposure_s=0.002, exposures_s=EXPOSURES_S[1:], adapted=False, spots=(),
        span_ns=72_000_000,
    )  # fmt: skip


def admitted(order: CameraOrder, messages) -> list[str | None]:
    return [order.admit(m) for m in messages]


def test_frames_in_order_and_cameras_apart_are_admitted():
    order = CameraOrder()
    messages = [frame(i, b, c) for b in range(2) for i in range(4) for c in ("cam0", "cam1")]
    assert admitted(order, messages) == [None] * len(messages)


def test_a_frame_twice_or_late_is_refused():
    order = CameraOrder()
    assert admitted(order, [frame(0), frame(1), frame(1), frame(0), frame(2)]) == [
        None, None, "repeated_frame", "out_of_order", None,
    ]  # fmt: skip


def test_a_camera_switching_forms_never_mixes_a_bracket_with_its_frames():
    """Frames of bracket 0 applied one by one, then bracket 0 whole: refused; bracket 1 whole
    is new; then a frame of bracket 1 again (its bracket was applied whole): refused; the
    frames of bracket 2 are new."""
    order = CameraOrder()
    steps = [*(frame(i, 0) for i in range(3)), whole(0), whole(1), frame(2, 1), frame(0, 2)]
    assert admitted(order, steps) == [None, None, None, "mixed_cycle", None, "mixed_cycle", None]


def test_reasons_are_the_documented_ones():
    assert set(ORDER_REASONS) == {"repeated_frame", "out_of_order", "mixed_cycle"}


def test_a_per_frame_message_names_its_bracket():
    with pytest.raises(MessageError, match="frame_count"):
        dataclasses.replace(frame(1), frame_count=1)
    with pytest.raises(MessageError, match="frame_count"):
        dataclasses.replace(whole(0), frame_count=4)


def test_replay_moves_a_per_frame_span_with_its_capture_time():
    from space.apps.replay import _restamped
    from space.messages import decode, encode

    moved = decode(_restamped(encode(frame(2)), 10**9), Observation)
    assert moved.timestamp_ns == frame(2).timestamp_ns + 10**9
    assert moved.span_bounds_ns == tuple(t + 10**9 for t in frame(2).span_bounds_ns)


def test_the_fusion_node_counts_what_it_refuses_and_goes_on(tmp_path):
    """A frame applied, the bracket holding it, the frame again: the node drops the two,
    counts them by reason in its status, and the next observations are fused as before."""
    from pathlib import Path

    from space.apps.bench.recorder import synthetic_traffic, write_synthetic_room
    from space.config import load_room
    from space.fusion.step import camera_models
    from space.messages import encode
    from space.nodes.fusion import FusionNode
    from space.sources.clock import SimulatedClock
    from space.transport import LocalBus

    example = Path(__file__).resolve().parents[1] / "deploy" / "room.example.toml"
    room = write_synthetic_room(load_room(example), tmp_path)
    cameras = camera_models(room)
    traffic = list(synthetic_traffic(room, cameras, duration_s=2.0, seed=7))
    clock = SimulatedClock(traffic[0][1].timestamp_ns)
    node = FusionNode(room, cameras, clock=clock)
    bus = LocalBus()
    node.start(bus)
    key, obs, _ = traffic[len(traffic) // 2]
    as_frame = dataclasses.replace(
        obs, frame_index=3, frame_count=4, frame_exposure_s=0.011, span_ns=None
    )
    as_bracket = dataclasses.replace(obs, span_ns=72_000_000)
    for k, o, _ in traffic[: len(traffic) // 2]:
        clock.sleep_until(o.timestamp_ns)
        bus.publish(k, encode(o))
    for message in (as_frame, as_bracket, as_frame):
        bus.publish(key, encode(message))
    assert node.stats.dropped == {"mixed_cycle": 1, "repeated_frame": 1}
    assert node.status().dropped == {"mixed_cycle": 1, "repeated_frame": 1}
    fused = node.stats.observations
    for k, o, _ in traffic[len(traffic) // 2 + 1 :]:
        clock.sleep_until(o.timestamp_ns)
        bus.publish(k, encode(o))
    assert node.stats.observations > fused
    node.stop()


def test_a_camera_says_what_it_publishes(tmp_path):
    from pathlib import Path

    from space.config import load_room
    from space.errors import ConfigError

    example = (Path(__file__).resolve().parents[1] / "deploy" / "room.example.toml").read_text()
    first = 'observations = "frame"\n'
    path = tmp_path / "room.toml"
    path.write_text(example)
    assert [c.observations for c in load_room(path).cameras] == ["frame"] * 4
    path.write_text(example.replace(first, 'observations = "bracket"\n', 1))
    room = load_room(path)
    assert [c.observations for c in room.cameras] == ["bracket", "frame", "frame", "frame"]
    path.write_text(example.replace(first, "", 1))  # a camera that does not say: bracket
    assert load_room(path).cameras[0].observations == "bracket"
    path.write_text(example.replace(first, 'observations = "frames"\n', 1))
    with pytest.raises(ConfigError, match="observations"):
        load_room(path)
