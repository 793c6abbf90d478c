"""The baseline of ``space bench ros2``: the smallest rclpy relay that does the same job, what a
lab would write by hand. It takes each position's JSON off Zenoh, copies stamp, position and
covariance into a ``PoseWithCovarianceStamped`` on ``/space/<room>/<robot>/pose`` and
publishes it, with no validation, naming or odometry. Its own process, like the node.

``python -m space.apps.bench.ros2_relay --config ROOM.toml`` (prints ``relay ready`` once
subscribed; SIGTERM ends it).
"""

from __future__ import annotations

import argparse
import json
import signal
import threading
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m space.apps.bench.ros2_relay")
    parser.add_argument("--config", type=Path, required=True)
    parser.add_argument("--depth", type=int, default=100)
    args = parser.parse_args(argv)

    from space.rosenv import ensure_ros_environment, use_discovery

    ensure_ros_environment()
    use_discovery("loopback")
    import rclpy
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.qos import QoSProfile
    from rclpy.signals import SignalHandlerOptions

    from space.config import load_room
    from space.messages import all_positions_key
    from space.transport import open_transport

    room = load_room(args.config)
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("space_bench_relay")
    qos = QoSProfile(depth=args.depth)
    publishers = {
        r.id: node.create_publisher(
            PoseWithCovarianceStamped, f"/space/{room.room}/{r.id}/pose", qos
        )
        for r in room.robots
    }

    def relay(_key: str, payload: bytes) -> None:
        data = json.loads(payload)
        publisher = publishers.get(data["robot"])
        if publisher is None:
            return
        msg = PoseWithCovarianceStamped()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(data["timestamp_ns"], 10**9)
        msg.header.frame_id = "map"
        p = msg.pose.pose.position
        p.x, p.y, p.z = data["position_m"]
        msg.pose.pose.orientation.w = 1.0
        cov = [0.0] * 36
        for i, row in enumerate(data["covariance_m2"]):
            cov[6 * i : 6 * i + 3] = row
        msg.pose.covariance = cov
        publisher.publish(msg)

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with open_transport(room.zenoh) as transport:
        transport.subscribe(all_positions_key(room.room), relay)
        print("relay ready", flush=True)
        stop.wait()
    node.destroy_node()
    rclpy.shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
