"""A Rerun recording stream and its sinks: an .rrd file, a running viewer, and/or a served
web viewer and gRPC server (bound to this machine by default).
"""

from __future__ import annotations

import collections
import logging
import math
import re
import socket
import subprocess
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any
from urllib.parse import quote

import rerun as rr

from space.runtime import sparse
from space.viz.blueprint import blueprint
from space.viz.names import APPLICATION_ID, VizError
from space.viz.program import quiet_env, rerun_cli
from space.viz.scene import Scene
from space.viz.writer import RrdAppender, finalise_rrd

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Sinks:
    """Where a recording goes: an ``rrd`` file, a running viewer's gRPC ``connect`` URL
    (``rerun+http://HOST:PORT/proxy``), and/or ``serve``: a web viewer and gRPC server on
    ``bind`` (127.0.0.1: this machine only) at ``web_port`` and ``grpc_port``.
    ``flush_s``: how often logged data is written out."""

    rrd: Path | None = None
    connect: str | None = None
    serve: bool = False
    bind: str = "127.0.0.1"
    grpc_port: int = 9876
    web_port: int = 9090
    server_memory_limit: str = "1GiB"
    flush_s: float = 1.0

    def __post_init__(self) -> None:
        if self.rrd is None and self.connect is None and not self.serve:
            raise VizError("recording: give a file (--rrd), a viewer (--connect) or --serve")
        if not (math.isfinite(self.flush_s) and self.flush_s > 0):
            raise VizError(f"recording: flush period must be > 0 s, got {self.flush_s}")


_ANSI = re.compile(r"\x1b\[[0-9;]*m")


class _Tail:
    """The last lines a server writes, read by a thread of its own so that its pipe never
    fills while it runs; ``ended`` once the server closed it (exited)."""

    def __init__(self, stream: IO[bytes], lines: int = 20) -> None:
        self.lines: collections.deque[str] = collections.deque(maxlen=lines)
        self.ended = threading.Event()
        threading.Thread(target=self._read, args=(stream,), daemon=True).start()

    def _read(self, stream: IO[bytes]) -> None:
        try:
            for raw in iter(stream.readline, b""):
                line = _ANSI.sub("", raw.decode(errors="replace")).strip()
                if line:
                    self.lines.append(line)
        finally:
            stream.close()
            self.ended.set()


def _reason(tail: _Tail) -> str:
    """The server's last line, without its time and log target: why it stopped."""
    tail.ended.wait(2.0)  # what it wrote before it exited, read to the end
    if not tail.lines:
        return ""
    line = tail.lines[-1]
    return (
        line.split(": ", 1)[1] if (" WARN " in line or " ERROR " in line) and ": " in line else line
    )


def _wait_for_ports(
    host: str,
    ports: dict[str, int],
    proc: subprocess.Popen,
    tail: _Tail,
    timeout_s: float,
) -> None:
    """Until the server listens on every one of ``ports`` (name: port); an error naming them
    all, with the server's reason, if it exits first (one taken port stops it)."""
    deadline = time.monotonic() + timeout_s
    probe = "127.0.0.1" if host in ("0.0.0.0", "") else "::1" if host == "::" else host
    where = ", ".join(f"{name} {host}:{port}" for name, port in ports.items())
    waiting = list(ports.values())
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            reason = _reason(tail)
            raise VizError(
                f"the viewer server ({where}) exited (code {proc.returncode})"
                + (f": {reason}" if reason else "")
            )
        if not waiting:
            return
        try:
            with socket.create_connection((probe, waiting[0]), timeout=0.2):
                waiting.pop(0)
                continue
        except OSError:
            time.sleep(0.05)
    raise VizError(f"the viewer server ({where}) did not listen within {timeout_s} s")


class Recording:
    """A Rerun recording stream with its sinks; ``close()`` flushes, stops a served viewer
    and finalises the file."""

    def __init__(self, scene: Scene, sinks: Sinks, recording_id: str | None = None) -> None:
        self.sinks = sinks
        self.server: subprocess.Popen | None = None
        self.web_url: str | None = None
        self.grpc_url: str | None = None
        self.stream = rr.RecordingStream(
            APPLICATION_ID,
            recording_id=recording_id,
            batcher_config=rr.ChunkBatcherConfig(flush_tick=sinks.flush_s),
        )
        self.stream.set_log_time_enabled(False)
        self.stream.set_log_tick_enabled(False)
        targets: list[Any] = []
        self.file: RrdAppender | None = None
        self._file_stream: rr.BinaryStream | None = None
        self._sink_failures = 0
        if sinks.rrd is not None:
            self.file = RrdAppender(sinks.rrd)
            self._file_stream = rr.binary_stream(self.stream)
            targets.append(self._file_stream)
        if sinks.connect is not None:
            targets.append(rr.GrpcSink(sinks.connect))
        if sinks.serve:
            self._serve()
            targets.append(rr.GrpcSink(self.grpc_url))
        try:
            self.stream.set_sinks(*targets)
            # Active, not only default: a viewer that shows the recording before its blueprint
            # arrives makes up a layout of its own, which a default blueprint would not replace.
            rr.send_blueprint(blueprint(scene), make_active=True, recording=self.stream)
        except (ValueError, RuntimeError) as exc:
            self._stop_server()
            raise VizError(f"recording: {exc}") from None

    def _serve(self) -> None:
        s = self.sinks
        cmd = [
            *rerun_cli(),
            "--serve-web",
            "--bind",
            s.bind,
            "--port",
            str(s.grpc_port),
            "--web-viewer-port",
            str(s.web_port),
            "--server-memory-limit",
            s.server_memory_limit,
        ]
        self.server = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            env=quiet_env(),
        )
        assert self.server.stderr is not None
        tail = _Tail(self.server.stderr)
        try:
            # A second process can bind a port between our choosing it and the server's bind,
            # so the server's own reason is part of the error.
            ports = {"gRPC": s.grpc_port, "web viewer": s.web_port}
            _wait_for_ports(s.bind, ports, self.server, tail, 20.0)
        except VizError:
            self._stop_server()
            raise
        host = "127.0.0.1" if s.bind in ("0.0.0.0", "::", "") else s.bind
        self.grpc_url = f"rerun+http://{host}:{s.grpc_port}/proxy"
        self.web_url = f"http://{host}:{s.web_port}/?url={quote(self.grpc_url, safe='')}"

    def flush(self) -> None:
        """Send what was logged to every sink; the file gets it with one write and an fsync
        (the first flush creates the file)."""
        try:
            self.stream.flush(timeout_sec=max(self.sinks.flush_s, 1.0))
        except RuntimeError as exc:  # a viewer that went away must not stop the file
            self._sink_failures += 1
            if sparse(self._sink_failures):
                log.warning("recording: a viewer sink failed to flush: %s", exc)
        if self.file is not None and self._file_stream is not None:
            data = self._file_stream.read(flush=False)
            if data:
                self.file.write(data)

    def _stop_server(self) -> None:
        if self.server is not None and self.server.poll() is None:
            self.server.terminate()
            try:
                self.server.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.server.kill()
                self.server.wait()

    def close(self, *, finalise: bool = True) -> None:
        """Flush and close every sink; ``finalise``: rewrite the file as one stream with an RRD
        footer indexing every chunk."""
        try:
            self.flush()
        finally:
            self.stream.disconnect()
            self._stop_server()
            if self.file is not None:
                self.file.close()
        if finalise and self.sinks.rrd is not None and Path(self.sinks.rrd).exists():
            finalise_rrd(self.sinks.rrd)
