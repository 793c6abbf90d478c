"""Running a process of the room: signals, logging set-up, sparse logging, one-line errors and
exit codes, shared by every node and application so each behaves the same way.

- :func:`on_signals`, :func:`stop_on_signals`: SIGINT and SIGTERM call an action (set a stop
  event) while inside.
- :func:`setup_logging`: one format for every node's log lines.
- :func:`sparse`: the rule for repeated events — log the 1st, 10th, 100th, then every 1000th.
- :func:`run_module`: a module's own ``python -m`` entry; a user's mistake (``SpaceError``) is one
  line on stderr and exit status 2, Ctrl-C exit status 130.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager

from space.errors import SpaceError

EXIT_OK = 0
EXIT_USER_ERROR = 2
EXIT_INTERRUPTED = 130

LOG_FORMAT = "%(asctime)s %(name)s %(levelname)s %(message)s"


def sparse(count: int) -> bool:
    """True for the counts whose event is worth a log line: 1, 10, 100, then every 1000th."""
    return count in (1, 10, 100) or (count > 0 and count % 1000 == 0)


def setup_logging(level: str | int = "INFO", default: int = logging.INFO) -> None:
    """Configure the root logger once for a node (``level``: a name such as ``"WARNING"``, or a
    number); an unknown name means ``default``."""
    if isinstance(level, str):
        level = getattr(logging, level.upper(), default)
    logging.basicConfig(level=level, format=LOG_FORMAT)


@contextmanager
def on_signals(action: Callable[[], object]) -> Iterator[None]:
    """SIGINT and SIGTERM call ``action`` while inside (main thread only); the previous handlers
    come back on the way out."""
    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, lambda *_: action())
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def stop_on_signals(stop: threading.Event) -> AbstractContextManager[None]:
    """SIGINT and SIGTERM set ``stop`` while inside (main thread only)."""
    return on_signals(stop.set)


def run_guarded(prog: str, run: Callable[[], int | None]) -> int:
    """Call ``run``; a ``SpaceError`` becomes one line ``prog: message`` on stderr and exit
    status 2, Ctrl-C exit status 130."""
    try:
        return int(run() or EXIT_OK)
    except SpaceError as exc:
        print(f"{prog}: {exc}", file=sys.stderr, flush=True)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED


def run_module(
    prog: str,
    description: str,
    add_arguments: Callable[[argparse.ArgumentParser], None],
    run: Callable[[argparse.Namespace], int | None],
    argv: list[str] | None = None,
) -> int:
    """A module's own ``python -m`` entry (the nodes, record, replay, bench fusion): parse its
    options, then run it under :func:`run_guarded`, as ``space`` does."""
    parser = argparse.ArgumentParser(prog=prog, description=description)
    add_arguments(parser)
    args = parser.parse_args(argv)
    return run_guarded(prog, lambda: run(args))
