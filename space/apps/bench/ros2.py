"""``space bench ros2 [--json]``: latency from a position's publication on Zenoh to its arrival
at a ROS 2 subscriber, through ``space ros2`` and, in the same run, through a minimal rclpy
relay (:mod:`space.apps.bench.ros2_relay`), and the positions lost, at the demo room's rate.

The room is the example room (``space.config.EXAMPLE_ROOM``) on a loopback router of the
bench's own; positions of its three robots on their trajectories are published from this
process at the rate the room's fusion publishes at most (every camera's bracket rate times the
robots: 4 × 10 × 3 = 120 a second), each stamped with ``time.time_ns()`` just before the
``put``. A real rclpy subscriber in this process (reliable, keep last 1000) takes the clock
again as each pose arrives; the two legs run one after the other, each node or relay in its
own process, DDS discovery on loopback only, in a ROS domain of the bench's own.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import random
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from space.config import EXAMPLE_ROOM, RoomConfig, ZenohSettings, dump_room, load_room
from space.messages import Position, encode, position_key
from space.processes import Child, free_port
from space.rosmsg import stamp_ns


class RosListener:
    """A real rclpy node subscribing to ``topics`` (odometry for a topic ending ``/odom``,
    poses otherwise) on its own executor thread; keeps every message with its arrival time
    (``time.time_ns()``)."""

    def __init__(self, topics: list[str], *, depth: int = 1000, reliable: bool = True) -> None:
        import rclpy
        import rclpy.qos as q
        from geometry_msgs.msg import PoseWithCovarianceStamped
        from nav_msgs.msg import Odometry
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        self._rclpy = rclpy
        self.context = rclpy.context.Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node("space_listener", context=self.context)
        policy = q.ReliabilityPolicy.RELIABLE if reliable else q.ReliabilityPolicy.BEST_EFFORT
        qos = q.QoSProfile(depth=depth, reliability=policy)
        self.received: dict[str, list[tuple[Any, int]]] = {t: [] for t in topics}
        self.subscriptions = [
            self.node.create_subscription(
                Odometry if topic.endswith("/odom") else PoseWithCovarianceStamped,
                topic,
                self._keeper(topic),
                qos,
            )
            for topic in topics
        ]
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._running = True
        self._thread = threading.Thread(target=self._spin, name="ros-listener", daemon=True)
        self._thread.start()

    def _keeper(self, topic: str) -> Callable[[Any], None]:
        kept = self.received[topic]
        return lambda msg: kept.append((msg, time.time_ns()))

    def _spin(self) -> None:
        while self._running and self.context.ok():
            self.executor.spin_once(timeout_sec=0.05)

    def matched(self) -> bool:
        """Whether every subscription has met a publisher."""
        return all(s.get_publisher_count() > 0 for s in self.subscriptions)

    def count(self) -> int:
        return sum(len(v) for v in self.received.values())

    def topic_names(self) -> set[str]:
        return {name for name, _ in self.node.get_topic_names_and_types()}

    def close(self) -> None:
        self._running = False
        self._thread.join(5)
        self.executor.shutdown()
        self.node.destroy_node()
        self._rclpy.shutdown(context=self.context)


def demo_rate_hz(room: RoomConfig) -> float:
    """Positions per second the room's fusion publishes at most: every camera's brackets per
    second times the robots."""
    return sum(c.bracket.rate_hz or 0.0 for c in room.cameras) * len(room.robots)


def bench_positions(room: RoomConfig, count: int, rate_hz: float, start_ns: int) -> list[Position]:
    """``count`` bound positions of the room's robots in turn on their trajectories."""
    out = []
    cov = ((4e-6, 0.0, 0.0), (0.0, 4e-6, 0.0), (0.0, 0.0, 9e-6))
    for i in range(count):
        robot = room.robots[i % len(room.robots)]
        t_ns = start_ns + round(i * 1e9 / rate_hz)
        xyz = robot.position_m(i / rate_hz)
        out.append(
            Position(
                room=room.room, robot=robot.id, track=1 + i % len(room.robots),
                timestamp_ns=t_ns, position_m=tuple(float(v) for v in xyz), covariance_m2=cov,
                velocity_m_s=(0.0, 0.0, 0.0), cameras=("cam0", "cam1"), identity_bound=True,
            )
        )  # fmt: skip
    return out


@dataclasses.dataclass
class Leg:
    """One leg's figures: latencies (ms) of the poses received, how many were sent."""

    name: str
    sent: int
    latencies_ms: np.ndarray

    def to_json(self) -> dict[str, Any]:
        lat = self.latencies_ms
        got = int(lat.size)
        pct = (lambda q: round(float(np.percentile(lat, q)), 3)) if got else (lambda q: None)
        return {
            "sent": self.sent, "received": got, "lost": self.sent - got,
            "p50_ms": pct(50), "p99_ms": pct(99), "max_ms": pct(100),
        }  # fmt: skip


def _publish_paced(transport: Any, positions: list[Position], rate_hz: float) -> dict:
    """Publish at ``rate_hz``; (robot, stamp ns) -> publication time (ns, wall clock)."""
    sent = {}
    start = time.monotonic()
    for i, pos in enumerate(positions):
        wait = start + i / rate_hz - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        payload = encode(pos)
        key = position_key(pos.room, pos.robot)
        sent[pos.robot, pos.timestamp_ns] = time.time_ns()
        transport.publish(key, payload)
    return sent


def run_leg(
    name: str, argv: list[str], ready_text: str, room: RoomConfig, positions: list[Position],
    rate_hz: float, workdir: Path,
) -> Leg:  # fmt: skip
    """Start the process ``argv``, subscribe to every robot's pose, publish ``positions``."""
    from space.transport import open_transport

    topics = [f"/space/{room.room}/{r.id}/pose" for r in room.robots]
    child = Child(name, argv, workdir / f"{name}.log", ready_text)
    listener = RosListener(topics)
    publisher = open_transport(room.zenoh)
    try:
        if not child.ready.wait(60):
            raise RuntimeError(f"{name} did not start: {child.error_line()}")
        deadline = time.monotonic() + 30
        while not listener.matched() and time.monotonic() < deadline:
            time.sleep(0.05)
        publisher.wait_for_subscribers(position_key(room.room, room.robots[0].id), 10)
        time.sleep(0.5)  # discovery settles
        sent = _publish_paced(publisher, positions, rate_hz)
        deadline = time.monotonic() + 5
        while listener.count() < len(positions) and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        publisher.close()
        listener.close()
        child.stop()
        child.wait(15)
    latencies = []
    for topic, items in listener.received.items():
        robot = topic.split("/")[-2]
        for msg, arrived_ns in items:
            published = sent.get((robot, stamp_ns(msg.header.stamp.sec, msg.header.stamp.nanosec)))
            if published is not None:
                latencies.append((arrived_ns - published) / 1e6)
    return Leg(name, len(positions), np.array(latencies))


def run_bench(seconds: float = 20.0, rate_hz: float | None = None) -> dict[str, Any]:
    """Both legs on the example room; the figures as a JSON-ready dict."""
    from space.rosenv import ensure_ros_environment, use_discovery
    from space.transport import open_transport

    ensure_ros_environment()
    use_discovery("loopback")
    os.environ["ROS_DOMAIN_ID"] = str(random.randint(100, 199))
    with tempfile.TemporaryDirectory(prefix="space-bench-ros2-") as tmp:
        workdir = Path(tmp)
        base = load_room(EXAMPLE_ROOM)
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        room = dataclasses.replace(
            base,
            zenoh=dataclasses.replace(base.zenoh, mode="client", connect=(endpoint,)),
            router=dataclasses.replace(base.router, listen=(endpoint,)),
        )
        config = dump_room(room, workdir / "room.toml")
        room = load_room(config)
        rate = rate_hz or demo_rate_hz(room)
        count = int(seconds * rate)
        env_child = [sys.executable, "-m"]
        legs = {
            "node": ("space-ros2", [*env_child, "space.nodes.ros2", "--config", str(config),
                                    "--depth", "1000", "--log-level", "WARNING"], "space ros2:"),
            "relay": ("rclpy-relay", [*env_child, "space.apps.bench.ros2_relay", "--config",
                                      str(config), "--depth", "1000"], "relay ready"),
        }  # fmt: skip
        results = {}
        with open_transport(ZenohSettings(mode="router", listen=(endpoint,))):
            for key, (name, argv, ready) in legs.items():
                start_ns = time.time_ns()
                positions = bench_positions(room, count, rate, start_ns)
                results[key] = run_leg(name, argv, ready, room, positions, rate, workdir).to_json()
    return {
        "rate_hz": rate,
        "seconds": seconds,
        "robots": len(room.robots),
        "cameras": len(room.cameras),
        **results,
    }


def format_report(result: dict[str, Any]) -> str:
    lines = [
        f"positions published on Zenoh -> arrival at a ROS 2 subscriber (rclpy, Fast DDS on "
        f"loopback), {result['rate_hz']:g} positions/s ({result['cameras']} cameras x their "
        f"brackets/s x {result['robots']} robots), {result['seconds']:g} s each",
        "",
        f"{'':24}{'p50 ms':>9}{'p99 ms':>9}{'max ms':>9}{'received':>10}{'lost':>6}",
    ]
    for key, label in (("node", "space ros2"), ("relay", "minimal rclpy relay")):
        r = result[key]

        def ms(v: float | None) -> str:
            return "—" if v is None else f"{v:.2f}"

        lines.append(
            f"{label:24}{ms(r['p50_ms']):>9}{ms(r['p99_ms']):>9}{ms(r['max_ms']):>9}"
            f"{r['received']:>6}/{r['sent']:<4}{r['lost']:>5}"
        )
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--seconds", type=float, default=20.0, help="publishing time per leg")
    parser.add_argument(
        "--rate-hz", type=float, default=None, help="positions per second (default: the room's)"
    )


def run(args: argparse.Namespace) -> int:
    result = run_bench(args.seconds, args.rate_hz)
    print(json.dumps(result) if args.json else format_report(result))
    return 0
