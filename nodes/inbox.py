"""A bounded inbox with its own worker thread: what a node hears, handled in arrival order.

A transport's callback must return at once, or the network's own buffers fill and drop what
they like, uncounted. :class:`Inbox` takes each message in constant time (``put``) and one
worker thread hands them to the node in the order they came. It holds at most ``capacity``
messages: when one more comes while it is full, the oldest waiting is dropped (it is the
stalest, and the newest is what a live room needs) and ``on_drop`` is told, so the node counts
it. Memory is bounded by ``capacity`` messages, and the time a message waits by ``capacity``
handling times.
"""

from __future__ import annotations

import collections
import logging
import threading
from collections.abc import Callable
from typing import Generic, TypeVar

log = logging.getLogger(__name__)
T = TypeVar("T")


class Inbox(Generic[T]):
    """``put(item)`` from any thread; ``handle(item)`` runs on the worker thread, oldest first.

    ``on_drop(item)`` is called (on the putting thread) for each item dropped because the inbox
    was full. ``close()`` handles what is still waiting, then ends the worker.
    """

    def __init__(
        self,
        capacity: int,
        handle: Callable[[T], None],
        on_drop: Callable[[T], None],
        *,
        name: str = "inbox",
    ) -> None:
        if capacity < 1:
            raise ValueError(f"an inbox holds at least 1 item, not {capacity}")
        self.capacity = capacity
        self._handle = handle
        self._on_drop = on_drop
        self._items: collections.deque[T] = collections.deque()
        self._ready = threading.Condition(threading.Lock())
        self._closed = False
        self._busy = False
        self.high_water = 0
        self._worker = threading.Thread(target=self._work, name=name, daemon=True)
        self._worker.start()

    def __len__(self) -> int:
        return len(self._items)

    def put(self, item: T) -> None:
        """Queue ``item``; drop the oldest waiting one if full (told to ``on_drop``)."""
        dropped = None
        with self._ready:
            if self._closed:
                dropped = item
            else:
                if len(self._items) >= self.capacity:
                    dropped = self._items.popleft()
                self._items.append(item)
                self.high_water = max(self.high_water, len(self._items))
                self._ready.notify()
        if dropped is not None:
            self._on_drop(dropped)

    def idle(self) -> bool:
        """Nothing waiting and nothing being handled."""
        with self._ready:
            return not self._items and not self._busy

    def _work(self) -> None:
        while True:
            with self._ready:
                while not self._items and not self._closed:
                    self._busy = False
                    self._ready.wait()
                if not self._items:
                    self._busy = False
                    return
                item = self._items.popleft()
                self._busy = True
            try:
                self._handle(item)
            except Exception:  # the handler counts its own failures; the worker lives on
                log.exception("inbox handler failed")

    def close(self, timeout_s: float = 10.0) -> None:
        """Handle what is waiting, then end the worker (idempotent)."""
        with self._ready:
            self._closed = True
            self._ready.notify()
        self._worker.join(timeout_s)
