"""Node processes started by one program (the demo): each node's output kept, its readiness
seen, and a progress line for people.

:class:`Child` starts a node in a session of its own (so a terminal's Ctrl-C reaches only the
program that started it, which stops nodes in a chosen order) that is sent SIGTERM if that
program dies, whatever way; its output (stdout and stderr) goes to a log file, the last lines
are kept for error messages, and ``ready`` is set when it prints its ready line.
:class:`Progress` is one status line, rewritten in place on a terminal.
"""

from __future__ import annotations

import collections
import contextlib
import ctypes
import os
import random
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path
from typing import TextIO

_EPHEMERAL = Path("/proc/sys/net/ipv4/ip_local_port_range")
_handed_out: set[int] = set()


def _ephemeral_range() -> tuple[int, int]:
    try:
        low, high = (int(v) for v in _EPHEMERAL.read_text().split())
    except (OSError, ValueError):
        return 32768, 60999
    return low, high


def _bindable(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        try:
            sock.bind((host, port))
        except OSError:
            return False
    return True


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nothing listens on at ``host`` now, below the system's ephemeral range.

    A port the kernel hands out for ``bind(host, 0)`` comes from the ephemeral range, which
    is also where every outgoing connection takes its source port: between this call and
    the server's own bind any connection on the machine may take it. Below the range only
    listeners bind, so the port stays free for whoever asked; it is not handed out twice
    by one process.
    """
    low, _ = _ephemeral_range()
    start = 20000 if low > 21000 else 1024
    rng = random.Random()  # seeded here: forked processes must not draw the same ports
    for _ in range(200 if low > start else 0):
        port = rng.randrange(start, low)
        if port not in _handed_out and _bindable(host, port):
            _handed_out.add(port)
            return port
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return sock.getsockname()[1]


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when its parent dies, whatever way (Linux)."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


class Child:
    """A node process: its output goes to ``log`` and the last lines are kept; ``ready`` is
    set when it prints a line starting with ``ready_text``."""

    def __init__(self, name: str, argv: list[str], log_path: Path, ready_text: str) -> None:
        self.name = name
        self.argv = argv
        self.ready = threading.Event()
        self.lines: collections.deque[str] = collections.deque(maxlen=30)
        self._ready_text = ready_text
        self._log = open(log_path, "w", encoding="utf-8")
        self.proc = subprocess.Popen(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            errors="replace",
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
            start_new_session=True,  # see the module notes
            preexec_fn=_die_with_parent,
        )
        self._reader = threading.Thread(target=self._read, name=f"{name}-output", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        with self._log:
            for line in self.proc.stdout:
                self._log.write(line)
                self._log.flush()
                text = line.rstrip()
                if text:
                    self.lines.append(text)
                if text.startswith(self._ready_text):
                    self.ready.set()

    def running(self) -> bool:
        return self.proc.poll() is None

    def error_line(self) -> str:
        """The node's last words: its last line of output, or how it ended."""
        self._reader.join(1.0)
        code = self.proc.poll()
        last = self.lines[-1] if self.lines else ""
        how = "still running" if code is None else f"exit status {code}"
        return f"{last} ({how})" if last else how

    def stop(self, sig: int = signal.SIGTERM) -> None:
        if self.running():
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(sig)

    def wait(self, timeout_s: float) -> int:
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait(5)


class Progress:
    """One status line on ``stream``: rewritten in place on a terminal, every few seconds
    otherwise."""

    def __init__(self, stream: TextIO, quiet: bool = False) -> None:
        self.stream = stream
        self.quiet = quiet
        self.tty = stream.isatty()
        self._last = 0.0
        self._width = 0

    def say(self, text: str) -> None:
        """A line that stays."""
        if self.quiet:
            return
        self.clear()
        print(text, file=self.stream, flush=True)

    def status(self, text: str) -> None:
        if self.quiet:
            return
        if self.tty:
            pad = max(0, self._width - len(text))
            self.stream.write("\r" + text + " " * pad)
            self.stream.flush()
            self._width = len(text)
        elif time.monotonic() - self._last >= 5.0:
            print(text, file=self.stream, flush=True)
            self._last = time.monotonic()

    def clear(self) -> None:
        if self.tty and self._width:
            self.stream.write("\r" + " " * self._width + "\r")
            self.stream.flush()
            self._width = 0
