"""The shared simulated clock: the conductor's rule, lockstep between participants, the cap at
real time, stalled and leaving participants, stopping."""

from __future__ import annotations

import math
import threading
import time

import pytest
from hypothesis import given
from hypothesis import strategies as st

from space.messages import (
    ClockGrant,
    ClockWait,
    MessageError,
    clock_grant_key,
    clock_wait_key,
    decode,
)
from space.simclock import ClockConductor, ClockStopped, SharedClock, next_grant
from space.transport import LocalBus

START = 1_000_000_000


@given(
    granted=st.integers(0, 10**6),
    waits=st.dictionaries(
        st.sampled_from("abcd"), st.one_of(st.none(), st.integers(0, 2 * 10**6)), min_size=1
    ),
    cap=st.integers(0, 3 * 10**6),
)
def test_a_grant_is_the_earliest_wish_when_everyone_waits_and_never_passes_the_cap(
    granted: int, waits: dict, cap: int
) -> None:
    grant = next_grant(granted, waits, waits.keys(), cap)
    everyone_waits = all(w is not None and w > granted for w in waits.values())
    if not everyone_waits:
        assert grant is None
        return
    earliest = min(min(waits.values()), cap)
    assert grant == (earliest if earliest > granted else None)


def test_nobody_to_wait_for_grants_nothing() -> None:
    assert next_grant(5, {"a": 10}, [], 100) is None


def test_the_clock_speaks_the_registry_messages_the_demo_has_always_sent() -> None:
    bus = LocalBus()
    heard: list[tuple[str, bytes]] = []
    bus.subscribe("space-sim/r/clock/**", lambda key, payload: heard.append((key, payload)))
    conductor = ClockConductor(bus, "r", ["cam0"], START, max_speed=math.inf)
    clock = SharedClock(bus, "r", START, "cam0")
    conductor.start()
    assert clock.sleep_until(START + 40)
    clock.close()
    conductor.stop()
    waits = [decode(p, ClockWait) for k, p in heard if k == clock_wait_key("r", "cam0")]
    grants = [decode(p, ClockGrant) for k, p in heard if k == clock_grant_key("r")]
    assert ClockWait("cam0", START + 40) in waits and waits[-1] == ClockWait("cam0", None)
    assert max(g.granted_ns for g in grants) == START + 40
    # The payloads as the room's processes sent them before the registry held them.
    assert decode(b'{"schema": "space.sim_grant/1", "granted_ns": 42}') == ClockGrant(42)
    old_wait = b'{"schema": "space.sim_wait/1", "participant": "cam0", "waiting_ns": null}'
    assert decode(old_wait) == ClockWait("cam0", None)


def test_a_malformed_clock_message_is_refused_in_one_line_and_moves_no_clock() -> None:
    bad = b'{"schema": "space.sim_grant/1", "granted_ns": -1}'
    with pytest.raises(MessageError, match=r"granted_ns: must not be negative") as info:
        decode(bad, ClockGrant)
    assert "\n" not in str(info.value)
    bus = LocalBus()
    clock = SharedClock(bus, "r", START)
    for payload in (bad, b"not json", b'{"schema": "space.sim_wait/1"}'):
        bus.publish(clock_grant_key("r"), payload)
    assert clock.now_ns() == START


def _run_participant(bus, name: str, targets: list[int], log: list, conductor) -> threading.Thread:
    clock = SharedClock(bus, "r", START, name)

    def body() -> None:
        for target in targets:
            assert clock.sleep_until(START + target)
            # Lockstep: no participant is ever past time the conductor has granted.
            log.append((name, target, conductor.granted_ns - START))
        clock.close()

    thread = threading.Thread(target=body, daemon=True)
    thread.start()
    return thread


def test_participants_move_in_lockstep_through_every_time_asked_for() -> None:
    bus = LocalBus()
    grants: list[int] = []
    conductor = ClockConductor(
        bus, "r", ["a", "b"], START, max_speed=math.inf, on_grant=lambda g: grants.append(g)
    )
    follower = SharedClock(bus, "r", START)
    conductor.start()
    log: list = []
    threads = [
        _run_participant(bus, "a", [10, 20, 30], log, conductor),
        _run_participant(bus, "b", [15, 30], log, conductor),
    ]
    for thread in threads:
        thread.join(5)
    conductor.stop()
    assert not any(t.is_alive() for t in threads)
    assert [g - START for g in grants] == [10, 15, 20, 30]
    assert all(target <= granted for _, target, granted in log)
    assert follower.now_ns() == START + 30


def test_time_never_runs_ahead_of_real_time_at_max_speed_one() -> None:
    bus = LocalBus()
    conductor = ClockConductor(bus, "r", ["a"], START, max_speed=1.0)
    clock = SharedClock(bus, "r", START, "a")
    conductor.start()
    wall0 = time.monotonic()
    stop = threading.Event()
    result: list[bool] = []
    sleeper = threading.Thread(
        target=lambda: result.append(clock.sleep_until(START + 10**12, stop)), daemon=True
    )
    sleeper.start()
    time.sleep(0.3)
    elapsed_ns = (time.monotonic() - wall0) * 1e9
    granted = conductor.granted_ns - START
    stop.set()
    sleeper.join(2)
    conductor.stop()
    assert 0 < granted <= elapsed_ns
    assert result == [False]  # still far from the time it asked for when told to stop


def test_the_limit_is_never_passed() -> None:
    bus = LocalBus()
    conductor = ClockConductor(bus, "r", ["a"], START, max_speed=math.inf, limit_ns=START + 50)
    clock = SharedClock(bus, "r", START, "a")
    conductor.start()
    assert clock.sleep_until(START + 50)
    stop = threading.Event()
    threading.Timer(0.2, stop.set).start()
    assert not clock.sleep_until(START + 51, stop)
    conductor.stop()
    assert conductor.granted_ns == START + 50


def test_the_room_is_done_once_every_participant_waits_past_the_limit() -> None:
    bus = LocalBus()
    conductor = ClockConductor(bus, "r", ["a", "b"], START, max_speed=math.inf, limit_ns=START + 50)
    clocks = {name: SharedClock(bus, "r", START, name) for name in ("a", "b")}
    conductor.start()
    assert not conductor.done()  # nobody has asked yet
    stop = threading.Event()
    at_limit = threading.Event()

    def a_body() -> None:
        clocks["a"].sleep_until(START + 50)
        at_limit.set()
        clocks["a"].sleep_until(START + 70, stop)  # its next frame: past the limit

    threading.Thread(target=a_body, daemon=True).start()
    b_done = threading.Event()
    threading.Thread(
        target=lambda: (clocks["b"].sleep_until(START + 60, stop), b_done.set()), daemon=True
    ).start()
    assert at_limit.wait(5)
    deadline = time.monotonic() + 5
    while not conductor.done() and time.monotonic() < deadline:
        time.sleep(0.01)
    assert conductor.done() and conductor.granted_ns == START + 50
    stop.set()
    assert b_done.wait(5)
    conductor.stop()


def test_a_participant_that_never_asks_is_left_out_and_one_that_leaves_is_forgotten() -> None:
    bus = LocalBus()
    conductor = ClockConductor(
        bus, "r", ["a", "silent", "leaver"], START, max_speed=math.inf, startup_s=0.3
    )
    conductor.start()
    leaver = SharedClock(bus, "r", START, "leaver")
    stop = threading.Event()
    threading.Thread(target=lambda: leaver.sleep_until(START + 5, stop), daemon=True).start()
    time.sleep(0.05)
    stop.set()
    leaver.close()
    clock = SharedClock(bus, "r", START, "a")
    assert clock.sleep_until(START + 100)
    conductor.stop()
    assert conductor.stalled == {"silent"}
    assert "leaver" in conductor.left


def test_a_stopped_clock_lets_a_frame_finish_only_while_time_is_granted() -> None:
    bus = LocalBus()
    stop = threading.Event()
    clock = SharedClock(bus, "r", START, "a", stop=stop, give_up_s=0.2)
    stop.set()
    with pytest.raises(ClockStopped, match="stopped"):
        clock.sleep_until(START + 10)  # a frame's wait: no one grants it
    assert not clock.sleep_until(START + 10, stop)  # the node's wait: told at once
    assert clock.sleep_until(START)  # the present needs no grant
