"""ROS 2 bytes: CDR through rosbags, type hashes against ROS 2's own, and rmw_zenoh's wire
format as its docs/design.md describes it, checked on the examples it gives and then on the
wire: ``space ros2 --wire rmw_zenoh`` on a real Zenoh router, its samples' key expressions,
attachments, CDR payloads (decoded by rosbags) and liveliness tokens.

No rmw_zenoh build is available here: these tests hold the node to the document, not to a
running rmw_zenoh."""

from __future__ import annotations

import re
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from ros2_support import loopback_room, wait_for
from test_rosmsg import COV, position

from space import roswire
from space.config import ZenohSettings
from space.messages import encode, position_key
from space.nodes.ros2 import main as ros2_main
from space.rosmsg import UNKNOWN_VARIANCE, ros_pose
from space.transport import liveliness_keys, open_transport, subscribe_attached

STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"


def test_cdr_round_trips_through_rosbags_with_every_field() -> None:
    fields = ros_pose(position(), "alpha", "map")
    pose = roswire.decode_cdr(roswire.pose_cdr(fields), roswire.POSE_TYPE)
    ts, frame, xyz, cov = roswire.pose_of(pose)
    assert (ts, frame, xyz) == (position().timestamp_ns, "map", position().position_m)
    assert cov == fields.pose_covariance
    q = pose.pose.pose.orientation
    assert (q.x, q.y, q.z, q.w) == (0.0, 0.0, 0.0, 1.0)
    odom = roswire.decode_cdr(roswire.odom_cdr(fields), roswire.ODOM_TYPE)
    assert odom.child_frame_id == "map"
    v = odom.twist.twist.linear
    assert (v.x, v.y, v.z) == position().velocity_m_s
    assert odom.twist.covariance[0] == UNKNOWN_VARIANCE
    assert roswire.pose_cdr(fields)[:4] == b"\x00\x01\x00\x00"  # CDR little-endian header


def test_type_hashes_are_ros_2s_own() -> None:
    # The design document's example hash for std_msgs/msg/String.
    assert roswire.type_hash("std_msgs/msg/String") == STRING_HASH
    # What ROS 2 itself reports for the pose type (rclpy's graph, a real publisher).
    rclpy = pytest.importorskip("rclpy")
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.signals import SignalHandlerOptions

    from space.rosenv import use_discovery

    use_discovery("loopback")
    context = rclpy.context.Context()
    rclpy.init(context=context, domain_id=201, signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = rclpy.create_node("space_hash_check", context=context)
        node.create_publisher(PoseWithCovarianceStamped, "/space/hash_check", 1)
        infos = node.get_publishers_info_by_topic("/space/hash_check")
        assert [str(i.topic_type_hash) for i in infos] == [roswire.type_hash(roswire.POSE_TYPE)]
        node.destroy_node()
    finally:
        rclpy.shutdown(context=context)


def test_key_expressions_tokens_and_qos_match_the_documents_examples() -> None:
    assert roswire.topic_key(0, "/chatter", "std_msgs/msg/String") == (
        f"0/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
    )
    assert roswire.topic_key(0, "/robot1/chatter", "std_msgs/msg/String").startswith(
        "0/robot1/chatter/std_msgs::msg::dds_::String_/"
    )
    talker = roswire.ZenohNode("8b20917502ee955ac4476e0266340d5c", 0, "talker", domain_id=2)
    assert talker.token() == "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/0/NN/%/%/talker"
    qos = roswire.qos_keyexpr("reliable", "volatile", 7)
    assert qos == "::,7:,:,:,,"
    assert talker.publisher_token(10, "/chatter", "std_msgs/msg/String", qos) == (
        "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
        f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,7:,:,:,,"
    )
    assert roswire.qos_keyexpr("best_effort", "transient_local", 42) == "2:1:,:,:,:,,"


def test_the_attachment_is_sequence_timestamp_and_gid_little_endian() -> None:
    gid = bytes(range(16))
    data = roswire.attachment(3, 1_800_000_000_123_456_789, gid)
    assert len(data) == 8 + 8 + 1 + 16
    assert data[:8] == (3).to_bytes(8, "little")
    assert data[8:16] == (1_800_000_000_123_456_789).to_bytes(8, "little")
    assert data[16] == 16 and data[17:] == gid
    assert roswire.parse_attachment(data) == (3, 1_800_000_000_123_456_789, gid)
    with pytest.raises(ValueError):
        roswire.parse_attachment(data[:-1])


def test_the_node_on_the_rmw_zenoh_wire_puts_what_the_document_describes(tmp_path: Path) -> None:
    room = loopback_room(tmp_path, ros2='wire = "rmw_zenoh"\nodometry = true\ndomain_id = 3\n')
    router = open_transport(ZenohSettings(mode="router", listen=room.zenoh.connect))
    node_session = open_transport(room.zenoh)
    listener = open_transport(room.zenoh)
    samples: list[tuple[str, bytes, bytes | None]] = []
    subscribe_attached(listener, "3/**", lambda k, p, a, _t: samples.append((k, p, a)))
    stop = threading.Event()
    ready = threading.Event()
    result: dict = {}

    def on_ready(bridge) -> None:
        result["bridge"] = bridge
        ready.set()

    def run() -> None:
        result["stats"] = ros2_main(
            room, transport=node_session, stop_event=stop, on_ready=on_ready
        )

    thread = threading.Thread(target=run)
    thread.start()
    try:
        assert ready.wait(10)
        # the node and a pose and an odometry publisher for each of the room's three robots
        assert wait_for(lambda: len(liveliness_keys(listener, "@ros2_lv/3/**")) >= 7)
        tokens = liveliness_keys(listener, "@ros2_lv/3/**")
        # the node's session knows the listener's subscription before the counted messages
        for topic, kind in (("pose", roswire.POSE_TYPE), ("odom", roswire.ODOM_TYPE)):
            key = roswire.topic_key(3, f"/space/demo/alpha/{topic}", kind)
            assert node_session.wait_for_subscribers(key, 10)
        sent = [position("alpha", 1_800_000_000_000_000_000 + i * 33_000_000) for i in range(5)]
        sent.insert(2, position("track-7"))
        publisher = open_transport(room.zenoh)
        assert publisher.wait_for_subscribers(position_key("demo", "alpha"), 5)
        before_ns = time.time_ns()
        stats = result["bridge"].stats
        for i, pos in enumerate(sent):  # one at a time: a burst's last put can be dropped
            publisher.publish(position_key(pos.room, pos.robot), encode(pos))
            assert wait_for(lambda i=i: stats.received + stats.bad > i, 10), stats
        publisher.publish(position_key("demo", "alpha"), b'{"schema": "space.position/1"')
        assert wait_for(lambda: len(samples) >= 10, 10), (
            [k for k, _, _ in samples],
            result["bridge"].stats,
        )
        assert wait_for(lambda: result["bridge"].stats.bad == 1, 10), result["bridge"].stats
        after_ns = time.time_ns()
        publisher.close()
    finally:
        stop.set()
        thread.join(10)
        for t in (listener, node_session, router):
            t.close()

    pose_key = roswire.topic_key(3, "/space/demo/alpha/pose", roswire.POSE_TYPE)
    odom_key = roswire.topic_key(3, "/space/demo/alpha/odom", roswire.ODOM_TYPE)
    assert pose_key.startswith(
        "3/space/demo/alpha/pose/geometry_msgs::msg::dds_::PoseWithCovarianceStamped_/RIHS01_"
    )
    assert {k for k, _, _ in samples} == {pose_key, odom_key}  # nothing for track-7
    stats = result["stats"]  # a message that does not decode is counted, not published
    assert (stats.published, stats.unidentified, stats.bad) == (5, 1, 1)

    # Liveliness: the node and one publisher per topic of every room robot, one session.
    nodes = [t for t in tokens if "/NN/" in t]
    assert len(nodes) == 1 and nodes[0].endswith("/NN/%/%/space_demo")
    session_id = nodes[0].split("/")[2]
    # Zenoh prints its 128-bit id in hex without leading zeros, as rmw_zenoh writes it.
    assert re.fullmatch(r"[0-9a-f]{1,32}", session_id) and not session_id.startswith("0")
    pubs = {t.split("/")[9]: t for t in tokens if "/MP/" in t}
    assert set(pubs) == {f"%space%demo%{r}%{k}" for r in ("alpha", "bravo", "charlie")
                         for k in ("pose", "odom")}  # fmt: skip
    pose_token = pubs["%space%demo%alpha%pose"]
    assert pose_token.split("/")[2] == session_id
    assert pose_token.endswith(
        f"/geometry_msgs::msg::dds_::PoseWithCovarianceStamped_/"
        f"{roswire.type_hash(roswire.POSE_TYPE)}/::,10:,:,:,,"
    )

    poses = [(p, a) for k, p, a in samples if k == pose_key]
    seqs, gids = [], set()
    for (payload, extra), pos in zip(poses, [p for p in sent if p.identity_bound], strict=True):
        seq, source_ns, gid = roswire.parse_attachment(extra)
        seqs.append(seq)
        gids.add(gid)
        assert before_ns <= source_ns <= after_ns
        ts, frame, xyz, cov = roswire.pose_of(roswire.decode_cdr(payload, roswire.POSE_TYPE))
        assert (ts, frame, xyz) == (pos.timestamp_ns, "map", pos.position_m)
        np.testing.assert_array_equal(np.reshape(cov, (6, 6))[:3, :3], np.array(COV))
    assert seqs == [1, 2, 3, 4, 5]
    assert gids == {roswire.gid(pose_token)}
