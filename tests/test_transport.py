"""Transports: LocalBus semantics in-process, and real Zenoh sessions on loopback between processes
(a router, a client publisher with a queryable, a client subscriber)."""

from __future__ import annotations

import contextlib
import itertools
import os
import selectors
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator

import pytest

from space.config import ZenohSettings
from space.messages import (
    Position,
    all_observations_key,
    all_positions_key,
    decode,
    observations_key,
    position_key,
)
from space.processes import free_port
from space.transport import LocalBus, TransportError, ZenohTransport, open_transport

# ----------------------------------------------------------------------------- LocalBus


def test_local_bus_delivers_by_key_expression_intersection() -> None:
    bus = LocalBus()
    got: dict[str, list[tuple[str, bytes]]] = {"one": [], "any": [], "exact": [], "other": []}
    bus.subscribe("space/demo/cameras/*/observations", lambda k, p: got["one"].append((k, p)))
    bus.subscribe("space/demo/**", lambda k, p: got["any"].append((k, p)))
    bus.subscribe("space/demo/cameras/cam1/observations", lambda k, p: got["exact"].append((k, p)))
    bus.subscribe("space/other/**", lambda k, p: got["other"].append((k, p)))
    bus.publish("space/demo/cameras/cam0/observations", b"a")
    bus.publish("space/demo/cameras/cam1/observations", b"b")
    bus.publish("space/demo/robots/alpha/position", b"c")
    bus.publish("space/demo/cameras/cam1/observations/extra", b"d")
    assert got["one"] == [
        ("space/demo/cameras/cam0/observations", b"a"),
        ("space/demo/cameras/cam1/observations", b"b"),
    ]
    assert [p for _, p in got["any"]] == [b"a", b"b", b"c", b"d"]
    assert got["exact"] == [("space/demo/cameras/cam1/observations", b"b")]
    assert got["other"] == []


def test_local_bus_wildcard_publish_reaches_intersecting_subscribers_as_zenoh_does() -> None:
    bus = LocalBus()
    got: list[str] = []
    bus.subscribe("space/demo/cameras/cam0/status", lambda k, p: got.append(k))
    bus.subscribe("space/demo/robots/alpha/position", lambda k, p: got.append(k))
    bus.publish("space/demo/cameras/*/status", b"x")
    assert got == ["space/demo/cameras/*/status"]


def test_local_bus_close_stops_delivery() -> None:
    bus = LocalBus()
    got: list[bytes] = []
    handle = bus.subscribe("a/**", lambda k, p: got.append(p))
    bus.publish("a/b", b"1")
    handle.close()
    handle.close()
    bus.publish("a/b", b"2")
    assert got == [b"1"]
    bus.close()
    with pytest.raises(TransportError, match="closed"):
        bus.publish("a/b", b"3")


def test_a_raising_callback_is_counted_and_does_not_stop_delivery(
    caplog: pytest.LogCaptureFixture,
) -> None:
    bus = LocalBus()
    got: list[bytes] = []

    def flaky(key: str, payload: bytes) -> None:
        if payload == b"boom":
            raise ValueError("bad payload")
        got.append(payload)

    bus.subscribe("a/*", flaky)
    bus.subscribe("a/*", lambda k, p: got.append(b"second:" + p))
    for payload in (b"1", b"boom", b"2", b"boom"):
        bus.publish("a/b", payload)
    assert got == [b"1", b"second:1", b"second:boom", b"2", b"second:2", b"second:boom"]
    assert bus.callback_errors == 2
    assert len([r for r in caplog.records if "bad payload" in r.getMessage()]) == 1


def test_callbacks_may_publish_and_unsubscribe_while_being_called() -> None:
    bus = LocalBus()
    got: list[str] = []
    handles = []

    def relay(key: str, payload: bytes) -> None:
        got.append(key)
        handles[0].close()
        bus.publish("out/x", payload)

    handles.append(bus.subscribe("in/*", relay))
    bus.subscribe("out/*", lambda k, p: got.append(k))
    bus.publish("in/a", b"1")
    bus.publish("in/a", b"2")
    assert got == ["in/a", "out/x"]


def test_local_bus_queryables_answer_matching_selectors() -> None:
    bus = LocalBus()
    seen: list[str] = []

    def latest(selector: str) -> list[tuple[str, bytes]]:
        seen.append(selector)
        return [
            ("space/demo/robots/alpha/position", b"A"),
            ("space/demo/robots/bravo/position", b"B"),
        ]

    bus.declare_queryable("space/demo/robots/*/position", latest)
    bus.declare_queryable(
        "space/demo/fusion/status", lambda s: [("space/demo/fusion/status", b"S")]
    )
    replies = bus.get("space/demo/robots/*/position?robot=alpha")
    assert replies == [
        ("space/demo/robots/alpha/position", b"A"),
        ("space/demo/robots/bravo/position", b"B"),
    ]
    assert seen == ["space/demo/robots/*/position?robot=alpha"]
    # the handler answers for every robot; only replies inside the query come back, as in Zenoh
    assert bus.get("space/demo/robots/alpha/position") == replies[:1]
    assert bus.get("space/demo/**") == [*replies, ("space/demo/fusion/status", b"S")]
    assert bus.get("space/elsewhere/**") == []


def test_a_raising_handler_is_counted_and_other_queryables_still_answer() -> None:
    bus = LocalBus()
    bus.declare_queryable("a/*", lambda s: [("a/b", b"ok"), ("z/z", b"outside")])
    bus.declare_queryable("a/b", lambda s: 1 / 0)
    assert bus.get("a/b") == [("a/b", b"ok")]
    assert bus.callback_errors == 1


def test_local_bus_knows_its_subscribers_at_once() -> None:
    bus = LocalBus()
    key = observations_key("t", "cam0")
    assert bus.wait_for_subscribers(key, 5.0) is False
    bus.subscribe(observations_key("t2", "cam0"), lambda k, p: None)
    assert bus.wait_for_subscribers(key, 5.0) is False
    handle = bus.subscribe(all_observations_key("t"), lambda k, p: None)
    assert bus.wait_for_subscribers(key, 5.0) is True
    handle.close()
    assert bus.wait_for_subscribers(key, 5.0) is False


def test_invalid_key_expressions_are_one_line_errors() -> None:
    bus = LocalBus()
    for bad in ("a//b", "a/**/**", "", "a/b/", "a?b"):
        with pytest.raises(TransportError, match="invalid key expression") as info:
            bus.subscribe(bad, lambda k, p: None)
        assert "\n" not in str(info.value) and ".rs:" not in str(info.value)


# ----------------------------------------------------------------------------- Zenoh, in process


def wait_for(predicate: Callable[[], object], timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def publish_numbers_until(publisher: ZenohTransport, key: str, done: Callable[[], bool]) -> bool:
    """Publish ``b"boom"`` (which the callbacks raise on) and then the next number, 1, 2, ...,
    on ``key`` until ``done()`` (within ``wait_for``'s time)."""
    numbers = itertools.count(1)

    def publish_pair() -> bool:
        publisher.publish(key, b"boom")
        publisher.publish(key, str(next(numbers)).encode())
        return done()

    return wait_for(publish_pair)


def test_zenoh_peers_on_loopback_deliver_count_callback_errors_and_answer_queries() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with (
        open_transport(ZenohSettings(mode="peer", listen=(endpoint,))) as a,
        open_transport(ZenohSettings(mode="peer", connect=(endpoint,))) as b,
    ):
        got: list[tuple[str, bytes]] = []

        def on_sample(key: str, payload: bytes) -> None:
            if payload == b"boom":
                raise RuntimeError("callback failure")
            got.append((key, payload))

        b.subscribe("space/t/**", on_sample)
        a.declare_queryable("space/t/robots/*/position", lambda s: [(s.split("?")[0], b"{}")])
        assert wait_for(lambda: b.get("space/t/robots/x/position", 0.5) != [])
        assert publish_numbers_until(a, "space/t/a", lambda: len(got) >= 3)
        numbers = [int(p) for _, p in got]
        assert numbers == list(range(numbers[0], numbers[0] + len(numbers)))
        assert {k for k, _ in got} == {"space/t/a"}
        assert b.callback_errors >= 3


def client(endpoint: str) -> ZenohTransport:
    return open_transport(ZenohSettings(mode="client", connect=(endpoint,)))


@contextlib.contextmanager
def router_and_two_clients() -> Iterator[tuple[ZenohTransport, ZenohTransport]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with (
        open_transport(ZenohSettings(mode="router", listen=(endpoint,))),
        client(endpoint) as first,
        client(endpoint) as second,
    ):
        yield first, second


def test_waiting_for_subscribers_through_a_router() -> None:
    key = observations_key("t", "cam0")
    with router_and_two_clients() as (pub, sub):
        sub.subscribe(all_observations_key("t2"), lambda k, p: None)
        assert pub.wait_for_subscribers(key, 0.3) is False, "another room's subscriber"
        stopped = threading.Event()
        stopped.set()
        assert pub.wait_for_subscribers(key, 600.0, stop=stopped) is False
        # A subscriber that comes while the publisher waits ends the wait.
        late = threading.Timer(0.2, sub.subscribe, (all_observations_key("t"), lambda k, p: None))
        late.start()
        try:
            assert pub.wait_for_subscribers(key, 10.0) is True
        finally:
            late.join()
        assert pub.wait_for_subscribers(key, 0.0) is True
        assert pub.wait_for_subscribers(observations_key("t", "cam1"), 10.0) is True
        assert pub.wait_for_subscribers(key + "/extra", 0.1) is False


def test_a_message_published_once_subscribers_are_reported_arrives() -> None:
    """A session that has found no subscriber for its publisher drops puts until the router
    tells it of one: a put right after a new subscription is lost (nearly every time on
    loopback) unless the publisher first waits for the subscriber to be reported."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    key = observations_key("t", "cam0")

    def first_message(pub: ZenohTransport, sub: ZenohTransport) -> list[bytes]:
        assert pub.wait_for_subscribers(key, 0.1) is False
        got: list[bytes] = []
        sub.subscribe(all_observations_key("t"), lambda k, p: got.append(p))
        assert pub.wait_for_subscribers(key, 10.0) is True
        pub.publish(key, b"first")
        wait_for(lambda: got, 5.0)
        return got

    with open_transport(ZenohSettings(mode="router", listen=(endpoint,))):
        for attempt in range(5):
            with client(endpoint) as pub, client(endpoint) as sub:
                assert first_message(pub, sub) == [b"first"], f"attempt {attempt}"


def test_timed_subscribers_get_each_message_s_publication_time() -> None:
    """The publishing session stamps each message as it puts it (through a router, which
    would otherwise stamp it itself on the way); the local bus gives the time of publish."""
    key = observations_key("t", "cam0")
    with router_and_two_clients() as (pub, sub):
        got: list[tuple[str, bytes, int | None]] = []
        sub.subscribe_timed(all_observations_key("t"), lambda k, p, t: got.append((k, p, t)))
        assert pub.wait_for_subscribers(key, 10.0)
        windows = []
        for n in range(5):
            before = time.time_ns()
            pub.publish(key, b"%d" % n)
            windows.append((before, time.time_ns()))
            time.sleep(0.02)
        assert wait_for(lambda: len(got) == 5)
    assert [(k, p) for k, p, _ in got] == [(key, b"%d" % n) for n in range(5)]
    for (_, _, published_ns), (before, after) in zip(got, windows, strict=True):
        assert published_ns is not None and before - 1000 <= published_ns <= after + 1000

    bus = LocalBus()
    heard: list[tuple[bytes, int | None]] = []
    bus.subscribe_timed("space/**", lambda k, p, t: heard.append((p, t)))
    before = time.time_ns()
    bus.publish(key, b"x")
    assert heard[0][0] == b"x" and before <= heard[0][1] <= time.time_ns()


def test_client_without_a_router_fails_with_one_line() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with pytest.raises(TransportError) as info:
        open_transport(ZenohSettings(mode="client", connect=(endpoint,)))
    message = str(info.value)
    assert endpoint in message and "\n" not in message and ".rs:" not in message


def test_router_on_a_port_in_use_fails_with_one_line() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_transport(ZenohSettings(mode="router", listen=(endpoint,))):
        with pytest.raises(TransportError, match="already in use") as info:
            open_transport(ZenohSettings(mode="router", listen=(endpoint,)))
    assert "\n" not in str(info.value)


# ----------------------------------------------------------------------------- Zenoh, processes

ROUTER = """
import sys
from space.config import ZenohSettings
from space.transport import open_transport
with open_transport(ZenohSettings(mode="router", listen=(sys.argv[1],))):
    print("ready", flush=True)
    sys.stdin.read()
"""

SUBSCRIBER = """
import sys, threading
from space.config import ZenohSettings
from space.messages import Observation, all_observations_key, decode
from space.transport import open_transport
want = int(sys.argv[2])
done = threading.Event()
def on_sample(key, payload):
    msg = decode(payload, Observation)
    print(key, msg.sequence, msg.spots[0].distance_m, flush=True)
    if msg.sequence >= want:
        done.set()
with open_transport(ZenohSettings(mode="client", connect=(sys.argv[1],))) as bus:
    bus.subscribe(all_observations_key("t"), on_sample)
    print("ready", flush=True)
    print("done" if done.wait(20) else "timeout", flush=True)
"""

PUBLISHER = """
import sys, threading, time
from space.config import ZenohSettings
from space.messages import Observation, Position, Spot, encode, observations_key, position_key
from space.transport import open_transport
stop = threading.Event()
threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
def latest(selector):
    return [
        (position_key("t", robot), encode(Position("t", robot, n, 10 + n, (n, 2.0, 0.3),
            ((1e-6, 0, 0), (0, 1e-6, 0), (0, 0, 1e-6)), (0.0, 0.0, 0.0), ("cam0",), True)))
        for n, robot in enumerate(("alpha", "bravo"))
    ]
spot = Spot(1.0, 2.0, 0.02, (0.0, 0.0, -1.0), 0.1, 10.0, 0.1, 3.5, 0.01, 5.0, ())
with open_transport(ZenohSettings(mode="client", connect=(sys.argv[1],))) as bus:
    bus.declare_queryable("space/t/robots/*/position", latest)
    print("ready", flush=True)
    sequence = 0
    while not stop.wait(0.01):
        msg = Observation("t", "cam0", sequence, time.time_ns(), 0.002, (0.009,), False, (spot,))
        bus.publish(observations_key("t", "cam0"), encode(msg))
        sequence += 1
"""


class Proc:
    """A child Python process whose stdout lines are read with a deadline."""

    def __init__(self, script: str, *args: str) -> None:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.popen = subprocess.Popen(
            [sys.executable, "-c", script, *args],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        self.selector = selectors.DefaultSelector()
        self.selector.register(self.popen.stdout, selectors.EVENT_READ)

    def line(self, timeout_s: float = 10.0) -> str:
        if not self.selector.select(timeout_s):
            raise AssertionError(f"no output within {timeout_s} s")
        text = self.popen.stdout.readline()
        if not text:
            raise AssertionError(f"process ended: {self.popen.stderr.read()[-2000:]}")
        return text.strip()

    def stop(self) -> int:
        try:
            self.popen.stdin.close()
            return self.popen.wait(5)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            return self.popen.wait(5)
        finally:
            self.selector.close()


@pytest.fixture
def procs() -> Iterator[list[Proc]]:
    started: list[Proc] = []
    yield started
    for proc in reversed(started):
        if proc.popen.poll() is None:
            proc.stop()
        for stream in (proc.popen.stdout, proc.popen.stderr):
            stream.close()


@pytest.mark.slow
def test_router_client_publisher_and_client_subscriber_in_separate_processes(
    procs: list[Proc],
) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = Proc(ROUTER, endpoint)
    procs.append(router)
    assert router.line() == "ready"
    subscriber = Proc(SUBSCRIBER, endpoint, "40")
    procs.append(subscriber)
    assert subscriber.line() == "ready"
    publisher = Proc(PUBLISHER, endpoint)
    procs.append(publisher)
    assert publisher.line() == "ready"

    received = []
    while (text := subscriber.line(15.0)) not in ("done", "timeout"):
        key, sequence, distance_m = text.split()
        received.append((key, int(sequence), float(distance_m)))
    assert text == "done"
    assert {key for key, _, _ in received} == {observations_key("t", "cam0")}
    sequences = [s for _, s, _ in received]
    assert sequences == list(range(sequences[0], sequences[-1] + 1)), "reliable, in order"
    assert sequences[-1] >= 40 and {d for _, _, d in received} == {3.5}

    with open_transport(ZenohSettings(mode="client", connect=(endpoint,))) as client:
        replies: list[tuple[str, bytes]] = []
        assert wait_for(lambda: bool(replies.extend(client.get(all_positions_key("t"))) or replies))
    by_key = {key: decode(payload, Position) for key, payload in replies}
    assert set(by_key) == {position_key("t", "alpha"), position_key("t", "bravo")}
    assert by_key[position_key("t", "bravo")].position_m == (1.0, 2.0, 0.3)

    assert publisher.stop() == 0
    assert router.stop() == 0
    assert subscriber.popen.wait(5) == 0


@pytest.mark.slow
def test_subscriber_sees_only_its_room(procs: list[Proc]) -> None:
    """Keys are not prefix-matched: another room's observations stay out of this room's wildcard."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = Proc(ROUTER, endpoint)
    procs.append(router)
    assert router.line() == "ready"
    with (
        open_transport(ZenohSettings(mode="client", connect=(endpoint,))) as pub,
        open_transport(ZenohSettings(mode="client", connect=(endpoint,))) as sub,
    ):
        got: list[str] = []
        sub.subscribe(all_observations_key("t"), lambda k, p: got.append(k))
        assert wait_for(
            lambda: (
                (
                    pub.publish(observations_key("t2", "cam0"), b"{}"),
                    pub.publish(observations_key("t", "cam1"), b"{}"),
                )
                and len(got) >= 3
            )
        )
        assert set(got) == {observations_key("t", "cam1")}


def test_an_inline_subscriber_is_called_on_the_receiving_thread_in_order() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with (
        open_transport(ZenohSettings(mode="peer", listen=(endpoint,))) as a,
        open_transport(ZenohSettings(mode="peer", connect=(endpoint,))) as b,
    ):
        threads: dict[str, set[str]] = {"inline": set(), "own": set()}
        got: dict[str, list[int]] = {"inline": [], "own": []}

        def on(kind: str) -> Callable[[str, bytes], None]:
            def callback(key: str, payload: bytes) -> None:
                if payload == b"boom":
                    raise RuntimeError("callback failure")
                threads[kind].add(type(threading.current_thread()).__name__)
                got[kind].append(int(payload))

            return callback

        b.subscribe("space/t/**", on("inline"), inline=True)
        b.subscribe("space/t/**", on("own"))
        assert publish_numbers_until(
            a, "space/t/a", lambda: len(got["inline"]) >= 20 and len(got["own"]) >= 20
        )
        for numbers in got.values():
            assert numbers == list(range(numbers[0], numbers[0] + len(numbers)))
        # Zenoh's own receiving thread is not one Python started; the binding's is
        assert threads == {"inline": {"_DummyThread"}, "own": {"Thread"}}
        assert b.callback_errors >= 2


COUNTER = """
import sys, threading
from space.config import ZenohSettings
from space.transport import open_transport
count = 0
def on_sample(key, payload):
    global count
    count += 1
with open_transport(ZenohSettings(mode="client", connect=(sys.argv[1],))) as bus:
    bus.subscribe("space/t/robots/*/position", on_sample, inline=True)
    print("ready", flush=True)
    for line in sys.stdin:  # one line: how many so far
        print(count, flush=True)
"""


@pytest.mark.slow
def test_bursts_of_a_hundred_messages_all_reach_a_subscriber_in_another_process(
    procs: list[Proc],
) -> None:
    """The fusion node publishes an observation's positions at once. Express publishers (a
    batch to each message, of the few the link's queue holds) delivered 41-45 % of such
    bursts; batched ones deliver every message."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_transport(ZenohSettings(mode="router", listen=(endpoint,))):
        counter = Proc(COUNTER, endpoint)
        procs.append(counter)
        assert counter.line() == "ready"
        keys = [position_key("t", f"r{i:03d}") for i in range(100)]
        with open_transport(ZenohSettings(mode="client", connect=(endpoint,))) as bus:
            assert all(bus.wait_for_subscribers(key, 10.0) for key in keys)
            for _ in range(20):
                for key in keys:
                    bus.publish(key, b"x" * 600)
                time.sleep(0.01)

            def count() -> int:
                counter.popen.stdin.write("\n")
                counter.popen.stdin.flush()
                return int(counter.line())

            assert wait_for(lambda: count() >= 2000, 10.0)
            assert count() == 2000
