"""A simulated clock shared by several processes over the network (lockstep simulated time).

A simulated room whose cameras cannot render in real time still needs one room clock: every
camera's frames, the fusion node's timestamp checks and the recorder's timelines must agree, or
identity codes and tracking fall apart. Separate processes with their own
:class:`~space.sources.clock.SimulatedClock` drift apart; this module keeps them in step.

A :class:`ClockConductor` (one per room) grants time; each *participant* (a simulated camera)
runs a :class:`SharedClock` that, when its node wants to sleep past the granted time, says how
far it wants to go (``wait``) and blocks. When every participant is blocked, the conductor
grants the earliest time any of them asked for, never running ahead of real time
(``max_speed``, simulated seconds per wall second). *Followers* (fusion node, recorder) run a
:class:`SharedClock` without a participant name: their ``now_ns`` is the granted time.

Simulated time therefore only moves on when the slowest camera has rendered its frame: each
bracket spans exactly its exposures, whatever the machine's load, and a run with the same seeds
sees the same frames. A participant that stops asking (hung, backing off after errors) for
``stall_s`` of wall time is left out until it asks again, so one stuck camera cannot stop the
room; one whose process ends says so on leaving (``close``) or is removed by whoever started it.

Messages (in the registry, :mod:`space.messages`, outside the room's ``space/<room>/**`` keys
so recordings do not carry them): :class:`~space.messages.ClockGrant` (``space.sim_grant/1``) on
``space-sim/<room>/clock/grant``; :class:`~space.messages.ClockWait` (``space.sim_wait/1``,
``waiting_ns`` null: leaving) on ``space-sim/<room>/clock/wait/<participant>``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Iterable, Mapping

from space.errors import SpaceError
from space.messages import (
    ClockGrant,
    ClockWait,
    all_clock_waits_key,
    clock_grant_key,
    clock_wait_key,
    decode,
    encode,
)
from space.transport import Closeable, Transport

log = logging.getLogger("space.simclock")


class ClockStopped(SpaceError):
    """The clock was stopped while a sleep that cannot be told so (no ``stop`` of its own,
    such as a simulated source's wait for its frame to end) was still not granted."""


def next_grant(
    granted_ns: int, waiting_ns: Mapping[str, int | None], active: Iterable[str], cap_ns: int
) -> int | None:
    """The conductor's rule: when every ``active`` participant waits beyond ``granted_ns``,
    the earliest time any asked for (no later than ``cap_ns``); None while one of them runs.

    ``waiting_ns``: participant -> the time it is blocked waiting for (None or missing: running
    or not yet heard). Returns None also when the result would not move time forward.
    """
    wanted = []
    for name in active:
        target = waiting_ns.get(name)
        if target is None or target <= granted_ns:
            return None
        wanted.append(target)
    if not wanted:
        return None
    grant = min(min(wanted), cap_ns)
    return grant if grant > granted_ns else None


class SharedClock:
    """The room's clock in one process (the :class:`~space.sources.clock.Clock` protocol).

    With ``participant`` (a camera), ``now_ns`` is this process's own time (starting at
    ``start_ns``, never going back) and ``sleep_until`` blocks until the conductor grants the
    time asked for. Without (a follower), ``now_ns`` is the latest granted time.
    ``stop``: the node's stop event. A sleep given its own ``stop`` returns False as soon as
    that is set (a node waiting for its next bracket). One without (a frame being exposed) is
    still granted for ``give_up_s`` after ``stop`` is set, so the bracket in progress can
    finish, then raises :class:`ClockStopped`, so a half-made bracket is dropped rather than
    published with frames at wrong times. Wait requests are repeated every ``repeat_s``.
    """

    def __init__(
        self,
        transport: Transport,
        room: str,
        start_ns: int,
        participant: str | None = None,
        *,
        stop: threading.Event | None = None,
        repeat_s: float = 1.0,
        give_up_s: float = 2.0,
    ) -> None:
        self.transport = transport
        self.room = room
        self.participant = participant
        self.stop = stop or threading.Event()
        self.repeat_s = repeat_s
        self.give_up_s = give_up_s
        self._now_ns = int(start_ns)
        self._granted_ns = int(start_ns)
        self._cond = threading.Condition()
        self._wait_key = None if participant is None else clock_wait_key(room, participant)
        self._handle: Closeable | None = transport.subscribe(clock_grant_key(room), self._on_grant)

    @property
    def granted_ns(self) -> int:
        return self._granted_ns

    def _on_grant(self, key: str, payload: bytes) -> None:
        granted = decode(payload, ClockGrant).granted_ns
        with self._cond:
            if granted > self._granted_ns:
                self._granted_ns = granted
                self._cond.notify_all()

    def now_ns(self) -> int:
        return self._now_ns if self.participant is not None else self._granted_ns

    def _ask(self, timestamp_ns: int | None) -> None:
        if self._wait_key is not None and self.participant is not None:
            wait = encode(ClockWait(self.participant, timestamp_ns))
            try:
                self.transport.publish(self._wait_key, wait)
            except Exception as exc:  # the network may be down; asking again later
                log.warning("clock: wait not published: %s", exc)

    def sleep_until(self, timestamp_ns: int, stop: threading.Event | None = None) -> bool:
        """Wait until the room's clock reaches ``timestamp_ns``; False if ``stop`` was set
        first; ClockStopped (see the class notes) if this clock's own ``stop`` was."""
        timestamp_ns = int(timestamp_ns)
        if stop is not None and stop.is_set():
            return False
        if timestamp_ns <= self.now_ns():
            return True
        next_ask = 0.0
        stopping_since: float | None = None
        with self._cond:
            while self._granted_ns < timestamp_ns:
                wall = time.monotonic()
                if stop is not None and stop.is_set():
                    return False
                if self.stop.is_set():
                    stopping_since = wall if stopping_since is None else stopping_since
                    if wall - stopping_since >= self.give_up_s:
                        raise ClockStopped(
                            f"the room's clock stopped at {self._granted_ns} ns, before "
                            f"{timestamp_ns} ns"
                        )
                if wall >= next_ask:
                    self._ask(timestamp_ns)
                    next_ask = wall + self.repeat_s
                self._cond.wait(0.05)
            if self.participant is not None:
                self._now_ns = max(self._now_ns, timestamp_ns)
        return True

    def close(self) -> None:
        """Unsubscribe and, for a participant, tell the conductor it is leaving."""
        handle, self._handle = self._handle, None
        if handle is not None:
            handle.close()
            self._ask(None)


class ClockConductor:
    """Grants the room's simulated time to ``participants`` (see the module notes).

    Time starts at ``start_ns`` and moves once every participant has asked (the start is a
    barrier: nothing runs ahead while a camera is still starting, up to ``startup_s`` of wall
    time). ``max_speed``: simulated seconds per wall second at most (``math.inf``: as fast as
    the participants go). ``limit_ns``: time never goes past it (None: no end).
    ``on_grant(granted_ns)`` is called after each grant is published.
    """

    def __init__(
        self,
        transport: Transport,
        room: str,
        participants: Iterable[str],
        start_ns: int,
        *,
        max_speed: float = 1.0,
        stall_s: float = 10.0,
        startup_s: float = 120.0,
        announce_s: float = 0.5,
        limit_ns: int | None = None,
        on_grant: Callable[[int], None] | None = None,
    ) -> None:
        self.transport = transport
        self.room = room
        self.start_ns = int(start_ns)
        self.max_speed = max_speed
        self.stall_s = stall_s
        self.startup_s = startup_s
        self.announce_s = announce_s
        self.on_grant = on_grant
        self.limit_ns = limit_ns
        self.expected = set(participants)
        self.stalled: set[str] = set()
        self.left: set[str] = set()
        self._granted_ns = self.start_ns
        self._waiting: dict[str, int | None] = {}
        self._heard: dict[str, float] = {}
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._handle: Closeable | None = None
        self._thread = threading.Thread(target=self._run, name="clock-conductor", daemon=True)
        self._wall_start: float | None = None
        self._created = time.monotonic()
        self.grants = 0

    @property
    def granted_ns(self) -> int:
        return self._granted_ns

    @property
    def started_wall_s(self) -> float | None:
        """``time.monotonic()`` when every participant had asked and time began to move."""
        return self._wall_start

    @property
    def active(self) -> set[str]:
        """Participants the next grant waits for."""
        return self.expected - self.stalled - self.left

    def start(self) -> None:
        self._handle = self.transport.subscribe(all_clock_waits_key(self.room), self._on_wait)
        self._thread.start()

    def _on_wait(self, key: str, payload: bytes) -> None:
        wait = decode(payload, ClockWait)
        participant, waiting = wait.participant, wait.waiting_ns
        with self._cond:
            if participant not in self.expected:
                return
            self._heard[participant] = time.monotonic()
            if waiting is None:
                self.left.add(participant)
                self._waiting.pop(participant, None)
            else:
                self._waiting[participant] = waiting
                if participant in self.stalled:
                    self.stalled.discard(participant)
                    log.warning("clock: %s is back", participant)
            self._cond.notify_all()

    def done(self) -> bool:
        """Whether every active participant is blocked waiting for a time past the granted
        one: all it had to do up to the granted time is done (its messages sent, since it
        asks for more time only after them). At ``limit_ns`` this is the run's end."""
        with self._cond:
            granted = self._granted_ns
            return all((self._waiting.get(n) or granted) > granted for n in self.active)

    def remove(self, participant: str) -> None:
        """Stop waiting for ``participant`` (its process has ended)."""
        with self._cond:
            self.left.add(participant)
            self._cond.notify_all()

    def _cap_ns(self, wall: float) -> int:
        if math.isinf(self.max_speed):
            cap = 2**63 - 1
        elif self._wall_start is None:
            cap = self._granted_ns
        else:
            cap = self.start_ns + round((wall - self._wall_start) * self.max_speed * 1e9)
        return cap if self.limit_ns is None else min(cap, self.limit_ns)

    def _find_stalled(self, wall: float) -> None:
        if self._wall_start is None:
            limit, since = self.startup_s, self._created
        else:
            limit, since = self.stall_s, None
        for name in self.active:
            target = self._waiting.get(name)
            if target is not None and target > self._granted_ns:
                continue
            heard = self._heard.get(name, since if since is not None else self._created)
            if wall - heard > limit:
                self.stalled.add(name)
                log.warning("clock: %s has not asked for time for %.0f s; going on without it",
                            name, wall - heard)  # fmt: skip

    def _run(self) -> None:
        next_announce = 0.0
        while not self._stop.is_set():
            with self._cond:
                wall = time.monotonic()
                self._find_stalled(wall)
                if (
                    self._wall_start is None
                    and self.active
                    and all(self._waiting.get(n) is not None for n in self.active)
                ):
                    self._wall_start = wall
                cap_ns = self._cap_ns(wall)
                grant = next_grant(self._granted_ns, self._waiting, self.active, cap_ns)
                if grant is None and wall < next_announce:
                    self._cond.wait(0.01)
                    continue
                if grant is not None:
                    self._granted_ns = grant
                    self.grants += 1
                granted = self._granted_ns
            next_announce = time.monotonic() + self.announce_s
            self.transport.publish(clock_grant_key(self.room), encode(ClockGrant(granted)))
            if grant is not None and self.on_grant is not None:
                self.on_grant(granted)
            if grant is not None and grant == cap_ns and grant != self.limit_ns:
                self._stop.wait(0.005)  # held back to real time

    def stop(self) -> None:
        """Stop granting (idempotent)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        handle, self._handle = self._handle, None
        if handle is not None:
            handle.close()
