"""The fusion node: every camera's observations -> identified robot positions on Zenoh.

:class:`FusionNode` subscribes to ``space/<room>/cameras/*/observations`` and runs each
observation, in the subscriber's callback thread, through :class:`~space.apps.replay.FusionStep`
(the same step offline replay uses, so a replayed recording reproduces the published
positions). Every position the step gives is published at once on
``space/<room>/robots/<robot>/position`` (``space.position/1``; publishers are declared once
per key by the transport); a queryable on ``space/<room>/robots/*/position`` answers the latest
position of every live robot or track, and ``space/<room>/fusion/status``
(``space.fusion_status/1``) reports rates, live tracks, dropped messages by reason, each
camera's last capture time and the cameras gone silent, once per ``status_period_s`` and at
once when a camera has been silent for ``camera_timeout_s``.

Bad input never ends the node: a message larger than ``MAX_OBSERVATION_BYTES`` (``too_large``,
dropped unread: an observation of a hundred spots is some 30 kB), one that does not decode (its
:class:`MessageError` reason: malformed_json, unknown_schema, unsupported_version,
invalid_field, non_finite), from a camera the room does not have (``unknown_camera``), on
another camera's key (``key_mismatch``) or room (``wrong_room``), stamped further than
``max_timestamp_skew_s`` in the past (``stale_timestamp``) or future (``future_timestamp``) of
the node's clock, too late for the tracker (``late``), from a camera whose clock is ahead of the
other cameras' by more than the tracker's ``max_lag_s`` (``clock_offset``, estimated by
:class:`~space.fusion.clock_offsets.ClockOffsets` from when its observations arrive; the
estimates are in the status: a clock behind looks the same as a slow link, and what comes too
late is dropped as ``late``), covering frames of its camera already applied
(``repeated_frame``, ``out_of_order``, ``mixed_cycle``:
:class:`~space.fusion.step.CameraOrder`), or that the step refuses (``fusion_error``) is
dropped, counted and logged the 1st, 10th, 100th, then every 1000th time per reason.

Overload: :func:`main` gives the node a bounded input queue (:class:`~space.nodes.inbox.Inbox`,
``QUEUE_SIZE`` observations). An observation heard while the node is idle is fused at once on
the receiving thread (no wake-up of another thread on its way: :meth:`Inbox.offer`); one heard
while another is being fused, or at once after one (it was waiting in the network), is queued
for the node's worker thread, and so is every one while the node's load (the share of its
recent time spent fusing, ``load`` in its status) is above ``inbox.MAX_INLINE_LOAD``: a
thread that fuses what it hears does not hear the next until it is done, so a backlog would
wait in the network, unbounded and uncounted. When observations come faster than it fuses,
the oldest waiting is dropped (``overload``), and so is one that waited longer than
``MAX_QUEUE_WAIT_S`` of the node's clock (a machine too busy to give the node its share), so
memory stays flat and no position waits for more than that. A node made without a queue
(``queue_size=0``, as tests on the in-process bus do) fuses every observation in the callback
itself.

With a snapshot file (``snapshot``, ``space fusion --snapshot FILE``) the node keeps which
robot each track was across a restart (:mod:`space.nodes.fusion_snapshot`): written once per
status period, read back and checked on start (a stale or malformed one is refused in one
line), so tracks near where the robots were come back bound at once.

``space fusion --config ROOM.toml`` runs it (:func:`add_arguments`, :func:`run`); SIGINT and
SIGTERM stop it cleanly within a second. With ``fusion.realtime_priority`` (or
``--realtime-priority``) above 0 its threads run under ``SCHED_FIFO`` (:mod:`space.realtime`),
asked for before the Zenoh session opens so that the session's callback threads have it; where
that is not permitted the node says so in one line and runs at normal priority.
"""

from __future__ import annotations

import argparse
import gc
import logging
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from space.config import RoomConfig, load_room
from space.fusion.clock_offsets import ClockOffsets
from space.fusion.step import FusionStep, camera_models
from space.geometry import CameraModel
from space.messages import (
    FusionStatus,
    MessageError,
    Observation,
    Position,
    all_observations_key,
    all_positions_key,
    decode,
    encode,
    fusion_status_key,
    observations_key,
    position_key,
)
from space.nodes import heap
from space.nodes.fusion_snapshot import (
    Restorer,
    SnapshotError,
    read_snapshot,
    remembered_now,
    write_snapshot,
)
from space.nodes.inbox import Inbox
from space.realtime import check_priority, current_scheduling, use_realtime_priority
from space.runtime import setup_logging, sparse
from space.security import add_credentials_argument, session_security
from space.sources.clock import Clock, WallClock
from space.transport import Closeable, Transport

log = logging.getLogger("space.fusion")
MAX_OBSERVATION_BYTES = 256 * 1024
QUEUE_SIZE = 32  # observations: at ~1 ms each, a position waits at most some 30 ms more
MAX_QUEUE_WAIT_S = 0.1
MISSING_MARGIN_S = 0.005  # a status this long after a camera's timeout expires names it


@dataclass
class FusionStats:
    """Counters since start: observations fused, positions published, messages dropped by
    reason, and errors of the transport when publishing."""

    observations: int = 0
    positions: int = 0
    dropped: dict[str, int] = field(default_factory=dict)
    publish_errors: int = 0


class FusionNode:
    """The fusion node's state and callbacks (see the module notes); :func:`main` runs it.

    ``cameras``: camera id -> calibrated model. ``clock``: the room's clock, against which
    observation timestamps are checked and status messages stamped (wall time by default).
    ``on_positions(observation, positions)`` is called after each fused observation
    (benches, viewers, tests). ``queue_size``: the bounded input queue's length (0: fuse in
    the transport's callback, always; else only while idle); ``max_queue_wait_s``: an
    observation that waited longer in it is dropped as overload (None: no bound).
    ``snapshot``: the identity snapshot file, read now and written by :meth:`save_snapshot`.
    """

    def __init__(
        self,
        room: RoomConfig,
        cameras: Mapping[str, CameraModel],
        *,
        clock: Clock | None = None,
        on_positions: Callable[[Observation, list[Position]], None] | None = None,
        queue_size: int = 0,
        max_queue_wait_s: float | None = MAX_QUEUE_WAIT_S,
        snapshot: Path | None = None,
    ) -> None:
        self.room = room
        self.params = room.fusion
        self.step = FusionStep(room, cameras)
        self.clock = clock or WallClock()
        self.on_positions = on_positions
        self.stats = FusionStats()
        self.skew_ns = round(self.params.max_timestamp_skew_s * 1e9)
        self._lock = threading.RLock()
        self._count_lock = threading.Lock()
        self._obs_keys = {c.id: observations_key(room.room, c.id) for c in room.cameras}
        self._position_keys: dict[str, str] = {}
        self._latest: dict[str, bytes] = {}
        self._last_capture_ns: dict[str, int] = {}
        self._last_heard_ns: dict[str, int] = {}
        self._started_ns = self.clock.now_ns()
        self._status_key = fusion_status_key(room.room)
        self._rate_mark = (time.monotonic(), 0, 0)
        self._transport: Transport | None = None
        self._handles: list[Closeable] = []
        self.clock_offsets = ClockOffsets(stale_ns=round(self.params.camera_timeout_s * 1e9))
        self._max_offset_s = self.step.engine.tracker.config.max_lag_s
        self._max_wait_ns = None if max_queue_wait_s is None else round(max_queue_wait_s * 1e9)
        self._inbox: Inbox[tuple[str, bytes, int]] | None = None
        if queue_size > 0:
            self._inbox = Inbox(queue_size, self._fuse_item, self._overloaded, name="fusion")
        self.snapshot = snapshot
        self.restorer: Restorer | None = None
        if snapshot is not None and snapshot.exists():
            try:
                remembered = read_snapshot(snapshot, room, self._started_ns)
            except SnapshotError as exc:
                log.warning("identity snapshot refused: %s", exc)
            else:
                self.restorer = Restorer(remembered, self._started_ns)
                log.info("identity snapshot: %s", ", ".join(sorted(remembered)) or "no robots")

    # --- wiring ------------------------------------------------------------------------------

    def start(self, transport: Transport) -> None:
        """Subscribe to the room's observations and declare the positions queryable."""
        self._transport = transport
        self._handles = [
            # With an input queue the callback fuses only when the node is idle, else queues:
            # it runs on the receiving thread.
            transport.subscribe(
                all_observations_key(self.room.room),
                self.on_observation,
                inline=self._inbox is not None,
            ),
            transport.declare_queryable(all_positions_key(self.room.room), self.answer),
        ]

    def stop(self) -> None:
        """Undeclare the subscription and the queryable (idempotent)."""
        handles, self._handles = self._handles, []
        for handle in handles:
            handle.close()
        if self._inbox is not None:
            self._inbox.close()

    def idle(self) -> bool:
        """Nothing waiting in the input queue nor being fused (always, without a queue)."""
        return self._inbox is None or self._inbox.idle()

    # --- observations in, positions out ------------------------------------------------------

    def drop(self, reason: str, key: str, detail: object) -> None:
        """Count and (sparsely) log one dropped message (never waits for the fusing thread)."""
        with self._count_lock:
            count = self.stats.dropped.get(reason, 0) + 1
            self.stats.dropped[reason] = count
        if sparse(count):
            log.warning("dropped %s on %s: %s (%d so far)", reason, key, detail, count)

    def on_observation(self, key: str, payload: bytes) -> None:
        """The subscriber callback: queue (or, without a queue, check, fuse and publish) one
        observation, stamped with the node's clock on arrival."""
        now_ns = self.clock.now_ns()
        if len(payload) > MAX_OBSERVATION_BYTES:  # never queued: the queue holds small ones
            self.drop("too_large", key, f"{len(payload)} bytes")
            return
        if self._inbox is not None:
            self._inbox.offer((key, payload, now_ns))
        else:
            self.fuse(key, payload, now_ns)

    def _overloaded(self, item: tuple[str, bytes, int]) -> None:
        assert self._inbox is not None
        self.drop("overload", item[0], f"input queue full ({self._inbox.capacity}), oldest dropped")

    def _fuse_item(self, item: tuple[str, bytes, int]) -> None:
        key, payload, now_ns = item
        # Waiting is measured on the node's clock: in simulated time (the demo) a loaded
        # machine slows the clock as well as the fusing, and nothing is stale for waiting so.
        waited_ns = self.clock.now_ns() - now_ns
        if self._max_wait_ns is not None and waited_ns > self._max_wait_ns:
            self.drop("overload", key, f"waited {waited_ns / 1e9:.3f} s in the input queue")
            return
        self.fuse(key, payload, now_ns)

    def fuse(self, key: str, payload: bytes, now_ns: int) -> None:
        """Check, fuse and publish one observation heard at ``now_ns`` (the node's clock)."""
        try:
            obs = decode(payload, Observation)
        except MessageError as exc:
            self.drop(exc.reason, key, exc)
            return
        expected_key = self._obs_keys.get(obs.camera)
        if obs.room != self.room.room:
            self.drop("wrong_room", key, f"observation of room {obs.room!r}")
            return
        if expected_key is None:
            self.drop("unknown_camera", key, f"camera {obs.camera!r} is not in the room")
            return
        if key != expected_key:
            self.drop("key_mismatch", key, f"observation of camera {obs.camera!r}")
            return
        skew_ns = obs.timestamp_ns - now_ns
        if abs(skew_ns) > self.skew_ns:
            reason = "stale_timestamp" if skew_ns < 0 else "future_timestamp"
            self.drop(reason, key, f"timestamp {skew_ns / 1e9:+.3f} s from the node's clock")
            return
        self.clock_offsets.add(obs.camera, now_ns, obs.timestamp_ns)
        offset_s = self.clock_offsets.offset_s(obs.camera, now_ns)
        if offset_s is not None and offset_s > self._max_offset_s:
            self.drop("clock_offset", key, f"camera {obs.camera}'s clock {offset_s:+.3f} s off "
                      "the other cameras'")  # fmt: skip
            return
        with self._lock:
            self._last_heard_ns[obs.camera] = now_ns
            last = self._last_capture_ns.get(obs.camera, 0)
            self._last_capture_ns[obs.camera] = max(last, obs.timestamp_ns)
            late = self.step.engine.tracker.dropped.get("late", 0)
            refused = self.step.refused.copy()
            # Each position is put as soon as the step makes it, unless a restored identity
            # snapshot may still rename them (then all are put once renamed).
            restoring = self.restorer is not None and self.restorer.active
            try:
                positions = self.step(obs, None if restoring else self._publish_one)
            except Exception as exc:  # the node never ends on one observation
                log.debug("fusion step failed on %s", key, exc_info=exc)
                self.drop("fusion_error", key, f"{type(exc).__name__}: {exc}")
                return
            if self.step.refused != refused:
                reason = next(iter(self.step.refused - refused))
                self.drop(reason, key, f"frames of camera {obs.camera!r} already applied")
                return
            if self.step.engine.tracker.dropped.get("late", 0) > late:
                self.drop("late", key, f"more than {self.step.engine.tracker.config.max_lag_s} "
                          "s behind the newest observation")  # fmt: skip
                return
            self.stats.observations += 1
            if restoring:
                assert self.restorer is not None
                positions = self.restorer.apply(self.step.engine, positions, now_ns)
                for position in positions:
                    self._publish_one(position)
        if self.on_positions is not None:
            self.on_positions(obs, positions)

    def _publish_one(self, pos: Position) -> None:
        """Encode one position, keep it as its robot's latest and put it on its key."""
        key = self._position_keys.get(pos.robot)
        if key is None:
            key = self._position_keys[pos.robot] = position_key(self.room.room, pos.robot)
        payload = encode(pos)
        self._latest[pos.robot] = payload
        transport = self._transport
        if transport is None:
            return
        try:
            transport.publish(key, payload)
        except Exception as exc:  # the network may be down; the node goes on
            self.stats.publish_errors += 1
            if sparse(self.stats.publish_errors):
                log.warning("position not published on %s: %s", key, exc)
            return
        self.stats.positions += 1

    # --- queries and status ------------------------------------------------------------------

    def _now_ns(self) -> int:
        tracker_ns = self.step.engine.tracker.time_ns
        now_ns = self.clock.now_ns()
        return now_ns if tracker_ns is None else max(now_ns, tracker_ns)

    def latest(self) -> dict[str, bytes]:
        """Robot or track name -> the encoded latest position of every live confirmed track
        (positions of tracks that died or were renamed on binding are forgotten)."""
        with self._lock:
            live = {e.name for e in self.step.engine.estimates(self._now_ns())}
            for name in [n for n in self._latest if n not in live]:
                del self._latest[name]
                del self._position_keys[name]
            return dict(self._latest)

    def answer(self, selector: str) -> list[tuple[str, bytes]]:
        """The queryable handler: every live latest position (the transport keeps those
        matching the selector)."""
        return [(self._position_keys[name], payload) for name, payload in self.latest().items()]

    def status(self) -> FusionStatus:
        """The status message now; rates are over the time since the previous call."""
        now_ns = self.clock.now_ns()
        timeout_ns = round(self.params.camera_timeout_s * 1e9)
        with self._lock:
            mark_s, mark_obs, mark_pos = self._rate_mark
            wall_s = time.monotonic()
            self._rate_mark = (wall_s, self.stats.observations, self.stats.positions)
            period_s = max(wall_s - mark_s, 1e-9)
            self.latest()  # forgets the positions of tracks that ended
            tracks = len(self.step.engine.estimates(self._now_ns()))
            heard = dict(self._last_heard_ns)
            captured = dict(self._last_capture_ns)
            observations = self.stats.observations - mark_obs
            with self._count_lock:
                dropped = dict(self.stats.dropped)
            positions = self.stats.positions - mark_pos
            offsets = self.clock_offsets.offsets_s(now_ns)
            ratios = self.step.range_check.ratios()
            samples = self.step.range_check.samples()
        missing = self._missing(heard, now_ns, timeout_ns)
        return FusionStatus(
            room=self.room.room,
            timestamp_ns=max(now_ns, 0),
            observations_per_s=observations / period_s,
            positions_per_s=positions / period_s,
            tracks=tracks,
            dropped=dropped,
            cameras=captured,
            missing_cameras=missing,
            clock_offsets_s={c: round(o, 4) for c, o in offsets.items()},
            queued=0 if self._inbox is None else len(self._inbox),
            range_ratios={c: round(r, 5) for c, r in ratios.items()},
            range_samples=samples,
            load=None if self._inbox is None else round(self._inbox.load, 4),
        )

    def _missing(self, heard: Mapping[str, int], now_ns: int, timeout_ns: int) -> tuple[str, ...]:
        return tuple(
            cam.id
            for cam in self.room.cameras
            if now_ns - heard.get(cam.id, self._started_ns) > timeout_ns
        )

    def missing_cameras(self) -> tuple[str, ...]:
        """The cameras not heard for more than ``camera_timeout_s`` (as the status says)."""
        with self._lock:
            heard = dict(self._last_heard_ns)
        timeout_ns = round(self.params.camera_timeout_s * 1e9)
        return self._missing(heard, self.clock.now_ns(), timeout_ns)

    def next_missing_ns(self) -> int | None:
        """When (the node's clock, ns) the next camera still heard will have been silent for
        ``camera_timeout_s``; None when every camera is missing already."""
        timeout_ns = round(self.params.camera_timeout_s * 1e9)
        now_ns = self.clock.now_ns()
        with self._lock:
            expiries = [
                self._last_heard_ns.get(cam.id, self._started_ns) + timeout_ns
                for cam in self.room.cameras
            ]
        pending = [t for t in expiries if t >= now_ns]
        return min(pending) if pending else None

    def save_snapshot(self) -> None:
        """Write the identity snapshot (if the node has a file for it)."""
        if self.snapshot is None:
            return
        with self._lock:
            now_ns = self._now_ns()
            robots = remembered_now(self.step.engine, now_ns)
        try:
            write_snapshot(self.snapshot, self.room.room, now_ns, robots)
        except OSError as exc:
            log.warning("identity snapshot not written: %s: %s", self.snapshot, exc.strerror)

    def publish_status(self) -> FusionStatus:
        """Publish (and return) the status message."""
        status = self.status()
        if self._transport is not None:
            try:
                self._transport.publish(self._status_key, encode(status))
            except Exception as exc:
                log.warning("status not published: %s", exc)
        return status


def main(
    room: RoomConfig,
    *,
    transport: Transport,
    cameras: Mapping[str, CameraModel] | None = None,
    stop_event: threading.Event | None = None,
    clock: Clock | None = None,
    status_period_s: float | None = None,
    on_ready: Callable[[FusionNode], None] | None = None,
    queue_size: int = QUEUE_SIZE,
    max_queue_wait_s: float | None = MAX_QUEUE_WAIT_S,
    snapshot: Path | None = None,
) -> FusionStats:
    """Run the fusion node of ``room`` on ``transport`` until ``stop_event`` is set; returns
    its counters.

    ``cameras`` defaults to the models in the cameras' calibration files. ``clock``: the
    room's clock (wall time by default). ``status_period_s`` defaults to the room's
    ``fusion.status_period_s``. ``on_ready(node)`` is called once subscribed. ``queue_size``:
    the bounded input queue's length (0: fuse in the transport's callback); ``max_queue_wait_s``
    the longest an observation may wait in it (None: no bound). ``snapshot``: the identity
    snapshot file (read on start, written every status period).
    """
    models = camera_models(room) if cameras is None else cameras
    node = FusionNode(room, models, clock=clock, queue_size=queue_size,
                      max_queue_wait_s=max_queue_wait_s, snapshot=snapshot)  # fmt: skip
    stop = stop_event or threading.Event()
    period_s = status_period_s or room.fusion.status_period_s
    node.start(transport)
    trimmer = heap.Trimmer()  # a flood's freed memory back to the system (space.nodes.heap)
    try:
        if on_ready is not None:
            on_ready(node)
        missing = node.publish_status().missing_cameras
        next_status_s = time.monotonic() + period_s
        while not stop.wait(_status_wait_s(node, next_status_s)):
            if time.monotonic() >= next_status_s:
                next_status_s = max(next_status_s + period_s, time.monotonic() + 0.5 * period_s)
                missing = node.publish_status().missing_cameras
                node.save_snapshot()
                trimmer.maybe_trim()
            elif node.missing_cameras() != missing:
                missing = node.publish_status().missing_cameras
    finally:
        node.stop()
        node.publish_status()
        node.save_snapshot()
    return node.stats


def _status_wait_s(node: FusionNode, next_status_s: float) -> float:
    """Seconds until the next periodic status, or until a camera goes silent for its
    ``camera_timeout_s`` if sooner (a camera that went silent is in a status at once, not up
    to a status period later)."""
    wait_s = next_status_s - time.monotonic()
    expiry_ns = node.next_missing_ns()
    if expiry_ns is not None:
        wait_s = min(wait_s, (expiry_ns - node.clock.now_ns()) / 1e9 + MISSING_MARGIN_S)
    return max(wait_s, 0.0)


# ----------------------------------------------------------------------------- command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``space fusion``."""
    parser.add_argument("--config", type=Path, required=True, help="room configuration TOML")
    parser.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING, ERROR")
    parser.add_argument(
        "--realtime-priority",
        type=int,
        default=None,
        help="SCHED_FIFO priority 1-99 for the node's threads, 0 normal scheduling "
        "(default: the room's fusion.realtime_priority)",
    )
    parser.add_argument(
        "--snapshot",
        type=Path,
        default=None,
        help="keep the robots' identities in this file across a restart",
    )
    add_credentials_argument(parser)


def run(args: argparse.Namespace) -> int:
    """``space fusion``: run the room's fusion node until SIGINT/SIGTERM."""
    from space.runtime import stop_on_signals
    from space.transport import open_transport

    setup_logging(args.log_level)
    priority = getattr(args, "realtime_priority", None)
    if priority is not None:
        check_priority(priority)
    room = load_room(args.config)
    security = session_security(room, "fusion", getattr(args, "credentials", None))
    cameras = camera_models(room)
    use_priority(room.fusion.realtime_priority if priority is None else priority)
    heap.fix_mmap_threshold()  # a flood's large payloads must not stay in the heap
    stop = threading.Event()
    with stop_on_signals(stop), open_transport(room.zenoh, security) as transport:
        log.info("fusion of room %s: %d cameras, %d robots, %s scheduling", room.room,
                 len(cameras), len(room.robots), current_scheduling())  # fmt: skip
        stats = main(room, transport=transport, cameras=cameras, stop_event=stop,
                     on_ready=_settle, snapshot=getattr(args, "snapshot", None))  # fmt: skip
    dropped = ", ".join(f"{k} {v}" for k, v in sorted(stats.dropped.items())) or "none"
    log.info(
        "fusion stopped: %d observations, %d positions, dropped: %s",
        stats.observations,
        stats.positions,
        dropped,
    )
    return 0


def use_priority(priority: int) -> None:
    """Run this thread and those it starts from now on (call before opening the Zenoh session)
    under ``SCHED_FIFO`` at ``priority`` (0: leave the scheduling alone); a warning if not
    permitted."""
    if priority > 0:
        problem = use_realtime_priority(priority)
        if problem is not None:
            log.warning("running at normal priority: %s", problem)


def _settle(_node: FusionNode) -> None:
    """Leave what start-up made (modules, the room, the cameras) out of garbage collection:
    a full collection scanning it all pauses the callback thread for milliseconds, which
    would be the tail of the observation -> position latency. Frozen as it is, without a
    collection first: one found nothing to free here (the collections during the imports had)
    and took 0.16 s, while the first observations waited for it."""
    gc.freeze()


def _cli(argv: list[str] | None = None) -> int:
    from space.runtime import run_module

    return run_module("space fusion", "Run the fusion node.", add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(_cli())
