"""Writing a recording's .rrd file: appended as it records, finalised on a clean stop.

A recording's file (:class:`RrdAppender`) is valid whenever its writer dies, SIGKILL included,
and holds everything up to the last flush. It starts with a complete RRD stream, with its
footer: the blueprint and the static scene as logged before the first flush. The rest of the
recording continues it as a second stream of the same recording without a footer; each flush
appends the complete messages logged since the last one with one write and an fsync. Memory
stays flat (an RRD footer indexes every chunk, so a writer that kept one up to date would grow
with the recording). ``rerun rrd verify`` accepts such a file, readers take in both streams (the
viewer and ``rerun.chunk.RrdReader``, which reads a file without a footer at its end by a scan),
and a clean stop rewrites it as one stream with a footer indexing every chunk
(:func:`finalise_rrd`).

A full disk (or a file-size limit) does not end the recording: an append that fails is cut
back to the file's last whole message (``ftruncate``), so the file stays valid with everything
written before; what could not be written waits in memory, up to ``pending_bytes``, and is
tried again at each later write, in order; past that bound, newer messages are dropped and
counted (``dropped_bytes``). ``problem`` says why the file is stuck (None while it is not).
"""

from __future__ import annotations

import errno
import os
import struct
import subprocess
import tempfile
from pathlib import Path

from space.viz.names import VizError
from space.viz.program import quiet_env, rerun_cli

_RRD_MAGIC = b"RRF2"
_STREAM_HEADER_BYTES = 12
_MESSAGE_HEADER = struct.Struct("<QQ")  # kind, payload length
_END_MESSAGE = 0  # then the stream footer
_CONTINUED_MESSAGES = (1, 2, 3)  # store info, chunk, blueprint activation


def stream_messages(data: bytes) -> list[memoryview]:
    """The messages of one complete RRD stream (header, messages, end message and footer),
    each with its message header, without the stream's header, end and footer: what continues
    a stream already open in a file. VizError if ``data`` is not such a stream."""
    view = memoryview(data)
    if bytes(view[:4]) != _RRD_MAGIC:
        raise VizError("recording: the SDK's output is not an RRD stream")
    out = []
    pos = _STREAM_HEADER_BYTES
    while pos + _MESSAGE_HEADER.size <= len(view):
        kind, size = _MESSAGE_HEADER.unpack_from(view, pos)
        if kind == _END_MESSAGE:
            return out
        end = pos + _MESSAGE_HEADER.size + size
        if kind not in _CONTINUED_MESSAGES or end > len(view):
            raise VizError(f"recording: unexpected RRD message (kind {kind}, {size} bytes)")
        out.append(view[pos:end])
        pos = end
    raise VizError("recording: an RRD stream from the SDK has no end message")


class RrdAppender:
    """An .rrd file that is valid whenever its writer dies (see the module notes).

    ``write(stream)`` takes one complete RRD stream as the SDK encodes it (a
    :class:`rerun.BinaryStream` read). The first becomes the file's head, kept whole with its
    footer and put in place atomically (written beside it, then renamed); the stream header that
    follows it opens the continuation. Each later one adds only its messages, with one write and
    an fsync, so the file always ends with whole messages, or with part of the last one if the
    writer was killed inside a write, which readers and ``rerun rrd verify`` take as the end.
    """

    def __init__(
        self, path: str | os.PathLike[str], *, pending_bytes: int = 64 * 1024 * 1024
    ) -> None:
        self.path = Path(path)
        self.bytes_written = 0
        self.pending_bytes = pending_bytes
        self.problem: str | None = None
        self.dropped_bytes = 0
        self.failures = 0
        self._pending: list[bytes] = []
        self._pending_size = 0
        self._fd: int | None = None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise VizError(f"{self.path}: cannot create its folder: {exc.strerror}") from None

    def write(self, stream: bytes) -> None:
        if self._fd is None:
            self._start(stream)
            return
        data = b"".join(stream_messages(stream))
        if data:
            if self._pending_size + len(data) <= self.pending_bytes:
                self._pending.append(data)
                self._pending_size += len(data)
            else:
                self.dropped_bytes += len(data)
        self.retry()

    @property
    def unwritten_bytes(self) -> int:
        """Bytes waiting in memory for room on the disk."""
        return self._pending_size

    def retry(self) -> None:
        """Append what waits, in order; on a full disk cut the file back to its last whole
        message and keep it waiting (``problem`` says why)."""
        if self._fd is None or not self._pending:
            return
        data = b"".join(self._pending)
        size, written = os.fstat(self._fd).st_size, self.bytes_written
        try:
            self._append(self._fd, data)
        except _NoRoom as exc:
            self.failures += 1
            self.problem = exc.reason
            os.ftruncate(self._fd, size)  # the file ends with whole messages again
            self.bytes_written = written
            return
        self._pending.clear()
        self._pending_size = 0
        self.problem = None

    def _append(self, fd: int, data: bytes) -> None:
        view = memoryview(data)
        while view:
            try:
                done = os.write(fd, view)
                if len(view) == done:
                    os.fsync(fd)
            except OSError as exc:
                if exc.errno in (errno.ENOSPC, errno.EFBIG, errno.EDQUOT):
                    raise _NoRoom(exc.strerror or str(exc)) from None
                raise VizError(f"{self.path}: cannot write the recording: {exc.strerror}") from None
            view = view[done:]
            self.bytes_written += done

    def _start(self, head: bytes) -> None:
        stream_messages(head)  # a whole stream, or refuse it
        tmp = self.path.with_name(f".{self.path.name}.part")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            try:
                self._write_all(fd, head + head[:_STREAM_HEADER_BYTES])
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, self.path)
            self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)
        except OSError as exc:
            raise VizError(f"{self.path}: cannot write the recording: {exc.strerror}") from None

    def _write_all(self, fd: int, data: bytes) -> None:
        view = memoryview(data)
        while view:
            try:
                done = os.write(fd, view)
            except OSError as exc:
                raise VizError(f"{self.path}: cannot write the recording: {exc.strerror}") from None
            view = view[done:]
            self.bytes_written += done

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


class _NoRoom(Exception):
    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def finalise_rrd(path: str | os.PathLike[str]) -> None:
    """Rewrite an .rrd file with compacted chunks and an RRD footer (what ``rerun rrd
    verify`` checks); also repairs a file whose writer was killed (its last partial message
    is dropped)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(suffix=".rrd", dir=path.parent, prefix=f".{path.stem}-")
    os.close(fd)
    cmd = [*rerun_cli(), "rrd", "optimize", str(path), "-o", tmp]
    done = subprocess.run(cmd, capture_output=True, text=True, env=quiet_env())
    if done.returncode != 0:
        os.unlink(tmp)
        last = (done.stderr.strip().splitlines() or ["no output"])[-1]
        raise VizError(f"{path}: cannot be finalised: {last}")
    os.chmod(tmp, path.stat().st_mode & 0o777)
    os.replace(tmp, path)
