"""The recorder: ``space record --config ROOM.toml [--rrd FILE] [--connect URL] [--serve]``.

Subscribes to everything published in the room (``space/<room>/**``) and logs it to Rerun
through ``space.viz``: to a file, to a running viewer, and/or serving the web viewer and a gRPC
server on 127.0.0.1 (``--bind`` to open it wider). Zenoh's callbacks only queue what they
hear; one worker thread draws it, so a slow sink never blocks the network. The queue is
bounded, in messages (``queue_size``, 5000: some seconds of a room's traffic) and in bytes
(``queue_bytes``, 8 MB: a flood of payloads of megabytes must not grow memory either): if
logging falls behind, messages are dropped and counted rather than memory grown. A message
larger than ``MAX_MESSAGE_BYTES`` (1 MB; the room's largest, a preview, is some tens of kB) is
never queued whole: only its head, to be counted as unreadable (``too_large``).

Unreadable messages (garbage on a room key) are counted by reason (``bad_reasons``) and a
bounded, rate-limited sample of them is kept in the recording, raw (their first 4 kB) with a
line in its status log saying why; once a second a line says how many more were counted and
not kept (:class:`space.viz.logger.RoomLogger`). A flood of them thus costs neither disk nor
memory.

Flushing: every ``--flush-s`` seconds (1 s by default) what was logged is appended to the file
with one write and an fsync. The file is valid at every moment: a recorder killed with SIGKILL
(or a machine that loses power) leaves a file that passes ``rerun rrd verify`` and holds every
message received up to the last flush, so at most the last period and a tenth of a second (the
drawing thread's batch) are lost. While recording, the file is its head (blueprint and static
scene, a complete RRD stream with its footer) continued without a footer
(:class:`space.viz.RrdAppender`), so memory stays flat however long it records. On
SIGINT/SIGTERM the recorder drains its queue and rewrites the file as one stream whose footer
indexes every chunk; ``rerun rrd optimize`` does the same for a file left by a killed recorder.

A full disk (or a file-size limit) does not stop the recorder: the file stays valid with
everything written up to then (an append that fails is cut back to its last whole message),
what comes meanwhile waits in memory (up to 64 MB, then newer messages are dropped and counted)
and is written once there is room again. It says so in one line when the file gets stuck and
in one when it writes again, and counts it in its stats (``disk_full``, ``unwritten_bytes``,
``dropped_bytes``). A file that cannot be finalised at the end (still no room) is left valid as
it is, with one line saying so.

The recording also keeps the room configuration and the cameras' calibration files (static,
under ``raw/config``), so ``space replay FILE.rrd`` can re-run fusion without them.
"""

from __future__ import annotations

import argparse
import queue
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from space.config import RoomConfig, load_room
from space.messages import room_key
from space.nodes import heap
from space.runtime import sparse, stop_on_signals
from space.security import add_credentials_argument, session_security
from space.transport import Transport
from space.viz import Recording, RoomLogger, Scene, Sinks, VizError, scene_from_room
from space.viz.logger import BAD_KEEP_BYTES

_STOP = object()
MAX_MESSAGE_BYTES = 1024 * 1024


@dataclass
class RecorderStats:
    """Messages logged (``received``, and by kind), dropped because the queue was full,
    unreadable ones (``bad``: by reason, and how many of them the recording keeps) and worker
    errors; the file: times it got stuck on a full disk, bytes waiting for room and bytes
    dropped because too many waited."""

    received: int = 0
    dropped: int = 0
    bad: int = 0
    bad_kept: int = 0
    bad_reasons: dict[str, int] = field(default_factory=dict)
    errors: int = 0
    kinds: dict[str, int] = field(default_factory=dict)
    disk_full: int = 0
    unwritten_bytes: int = 0
    dropped_bytes: int = 0


class FileWatch:
    """Says in one line when the recording's file gets stuck on a full disk and in one when it
    writes again; keeps the counts in ``stats``."""

    def __init__(self, recording: Recording, stats: RecorderStats) -> None:
        self.file = recording.file
        self.stats = stats
        self.stuck = False

    def check(self) -> None:
        file = self.file
        if file is None:
            return
        self.stats.unwritten_bytes = file.unwritten_bytes
        self.stats.dropped_bytes = file.dropped_bytes
        if file.problem is not None and not self.stuck:
            self.stuck = True
            self.stats.disk_full += 1
            print(f"space record: {file.path}: cannot write ({file.problem}); the file is "
                  "valid up to here, keeping what comes in memory and writing it when there "
                  "is room", file=sys.stderr, flush=True)  # fmt: skip
        elif file.problem is None and self.stuck:
            self.stuck = False
            print(f"space record: {file.path}: writing again ({file.dropped_bytes} bytes "
                  "dropped while it could not)", file=sys.stderr, flush=True)  # fmt: skip


class Recorder:
    """Logs a room's traffic into a :class:`~space.viz.Recording`; ``start(transport)``
    subscribes, ``stop()`` unsubscribes and drains. ``clock_ns``: the receive clock."""

    def __init__(
        self,
        room: RoomConfig,
        recording: Recording,
        *,
        scene: Scene | None = None,
        queue_size: int = 5_000,
        queue_bytes: int = 8 * 1024 * 1024,
        clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self.room = room
        self.recording = recording
        self.logger = RoomLogger(recording.stream, scene or scene_from_room(room))
        self.stats = RecorderStats()
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=queue_size)
        self._queue_bytes = queue_bytes
        self._queued_bytes = 0
        self._bytes_lock = threading.Lock()
        self._clock_ns = clock_ns
        self._handle: Any = None
        self._worker = threading.Thread(target=self._work, name="recorder", daemon=True)

    def _on_sample(self, key: str, payload: bytes) -> None:
        length = len(payload)
        if length > MAX_MESSAGE_BYTES:  # only its head waits, to be counted as unreadable
            payload = payload[:BAD_KEEP_BYTES]
        size = len(payload)
        with self._bytes_lock:
            if self._queued_bytes + size > self._queue_bytes:
                self.stats.dropped += 1
                return
            self._queued_bytes += size
        try:
            self._queue.put_nowait((key, payload, self._clock_ns(), length))
        except queue.Full:
            self._dequeued(size)
            self.stats.dropped += 1

    def _dequeued(self, size: int) -> None:
        with self._bytes_lock:
            self._queued_bytes -= size

    def _work(self) -> None:
        while True:
            try:
                item = self._queue.get(timeout=self.logger.batch_s)
            except queue.Empty:
                self.logger.flush()
                continue
            if item is _STOP:
                self.logger.flush(final=True)
                return
            key, payload, received_ns, length = item
            self._dequeued(len(payload))
            try:
                self.logger.handle(key, payload, received_ns, length)
            except Exception as exc:  # a drawing bug must not stop the recording
                self.stats.errors += 1
                if sparse(self.stats.errors):
                    print(f"space record: {item[0]}: {exc}", file=sys.stderr)
            self.stats.received += 1  # counted once handled

    def start(self, transport: Transport) -> None:
        """Log the static scene and configuration, write them out (a file starts here), then
        subscribe."""
        self.logger.log_scene()
        self.logger.log_config(self.room)
        self.recording.flush()
        self._worker.start()
        self._handle = transport.subscribe(room_key(self.room.room), self._on_sample)

    def worker_cpu_s(self) -> float:
        """CPU time (s) the drawing thread has used so far (0 before start, after stop)."""
        ident = self._worker.ident
        if ident is None or not self._worker.is_alive():
            return 0.0
        return time.clock_gettime(time.pthread_getcpuclockid(ident))

    def stop(self) -> RecorderStats:
        if self._handle is not None:
            self._handle.close()
            self._handle = None
        if self._worker.is_alive():
            self._queue.put(_STOP)
            self._worker.join()
        self.stats.bad = self.logger.bad
        self.stats.bad_kept = self.logger.bad_kept
        self.stats.bad_reasons = dict(self.logger.bad_reasons)
        self.stats.kinds = dict(self.logger.counts)
        return self.stats


def main(
    room: RoomConfig,
    transport: Transport,
    sinks: Sinks,
    *,
    stop_event: threading.Event,
    finalise: bool = True,
    on_ready: Callable[[Recording], None] | None = None,
) -> RecorderStats:
    """Record ``room`` from ``transport`` into ``sinks`` until ``stop_event`` is set, flushing
    every ``sinks.flush_s``; then drain, close and (``finalise``) give the file its footer."""
    recording = Recording(scene_from_room(room), sinks)
    recorder = Recorder(room, recording)
    watch = FileWatch(recording, recorder.stats)
    trimmer = heap.Trimmer()  # a flood's freed memory back to the system (space.nodes.heap)
    try:
        recorder.start(transport)
        if on_ready is not None:
            on_ready(recording)
        while not stop_event.wait(sinks.flush_s):
            recording.flush()
            watch.check()
            trimmer.maybe_trim()
    finally:
        stats = recorder.stop()
        try:
            recording.close(finalise=finalise)
        except VizError as exc:  # no room to finalise: the file is valid as it is
            print(f"space record: {exc}; the file is left valid as it was written",
                  file=sys.stderr, flush=True)  # fmt: skip
        watch.check()
    return stats


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``space record``."""
    parser.add_argument("--config", type=Path, required=True, help="room TOML")
    parser.add_argument("--rrd", type=Path, default=None, help="write the recording here")
    parser.add_argument(
        "--connect", default=None, metavar="URL", help="a viewer, rerun+http://HOST:PORT/proxy"
    )
    parser.add_argument("--serve", action="store_true", help="serve the web viewer")
    parser.add_argument(
        "--bind", default="127.0.0.1", help="address --serve listens on (default 127.0.0.1)"
    )
    parser.add_argument("--grpc-port", type=int, default=9876, help="--serve's gRPC port")
    parser.add_argument("--web-port", type=int, default=9090, help="--serve's web viewer port")
    parser.add_argument(
        "--server-memory-limit", default="1GiB", help="what --serve buffers for late viewers"
    )
    parser.add_argument(
        "--flush-s",
        type=float,
        default=1.0,
        help="write to the file every this many seconds (default 1); killed, even with "
        "SIGKILL, the recorder leaves a valid file holding all up to the last write",
    )
    parser.add_argument("--duration-s", type=float, default=None, help="stop after this long (s)")
    add_credentials_argument(parser)


def _describe(sinks: Sinks, recording: Recording) -> str:
    parts = []
    if sinks.rrd is not None:
        parts.append(f"file {sinks.rrd}")
    if sinks.connect is not None:
        parts.append(f"viewer {sinks.connect}")
    if recording.web_url is not None:
        parts.append(f"web viewer {recording.web_url}")
    return ", ".join(parts)


def run(args: argparse.Namespace) -> int:
    """``space record``: record until SIGINT/SIGTERM (or ``--duration-s``)."""
    from space.transport import open_transport

    room = load_room(args.config)
    security = session_security(room, "recorder", getattr(args, "credentials", None))
    sinks = Sinks(
        rrd=args.rrd,
        connect=args.connect,
        serve=args.serve,
        bind=args.bind,
        grpc_port=args.grpc_port,
        web_port=args.web_port,
        server_memory_limit=args.server_memory_limit,
        flush_s=args.flush_s,
    )
    stop_event = threading.Event()
    if args.duration_s is not None:
        timer = threading.Timer(args.duration_s, stop_event.set)
        timer.daemon = True
        timer.start()

    def ready(recording: Recording) -> None:
        print(
            f"recording room {room.room} -> {_describe(sinks, recording)} "
            f"(flush every {sinks.flush_s:g} s)",
            flush=True,
        )

    heap.fix_mmap_threshold()  # a flood's large payloads must not stay in the heap
    with stop_on_signals(stop_event), open_transport(room.zenoh, security) as transport:
        stats = main(room, transport, sinks, stop_event=stop_event, on_ready=ready)
    kinds = ", ".join(f"{k} {v}" for k, v in sorted(stats.kinds.items())) or "nothing"
    full = ""
    if stats.disk_full:
        full = (f"; disk full {stats.disk_full} times, {stats.dropped_bytes} bytes dropped, "
                f"{stats.unwritten_bytes} never written")  # fmt: skip
    bad = ""
    if stats.bad:
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(stats.bad_reasons.items()))
        bad = f"; unreadable {stats.bad} ({reasons}), {stats.bad_kept} of them kept"
    print(f"recorded {stats.received} messages ({kinds}); dropped {stats.dropped}{bad}{full}",
          flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    from space.runtime import run_module

    sys.exit(run_module("space record", __doc__.splitlines()[0], add_arguments, run))
