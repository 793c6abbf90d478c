"""A bounded inbox with its own worker thread: what a node hears, handled in arrival order.

A transport's callback must return at once, or the network's own buffers fill and drop what
they like, uncounted. :class:`Inbox` takes each message in constant time (``put``) and one
worker thread hands them to the node in the order they came. It holds at most ``capacity``
messages: when one more comes while it is full, the oldest waiting is dropped (it is the
stalest, and the newest is what a live room needs) and ``on_drop`` is told, so the node counts
it. Memory is bounded by ``capacity`` messages, and the time a message waits by ``capacity``
handling times.

Handing a message to the worker wakes a sleeping thread, often on another CPU: on a virtual
machine that wake-up alone can take longer than handling the message, and the message's bytes
are then read cold on that CPU. :meth:`Inbox.offer` handles the message on the calling (the
receiving) thread instead when nothing is waiting or being handled and the caller is not
draining a backlog of its own (its previous message ended at least ``min_gap_s`` before this
one came: a message that was waiting in the network's buffers comes at once after it). Whatever
the caller hears while it handles one waits in the network for that one handling only; a
backlog goes to the worker as before, bounded and counted.

Nor does it while the node is loaded: the inbox keeps the share of the recent time spent
handling (:attr:`Inbox.load`, over about the last ``LOAD_WINDOW_S``, older time weighing
exponentially less) and above ``max_inline_load`` every message goes to the worker. A caller
that handles what it hears does not hear the next message until it is done, so where
messages come faster than they are handled the backlog would build up in the network's
buffers, unseen, unbounded and uncounted (on a slow machine the next waiting message can take
longer than ``min_gap_s`` to be delivered, so the gap alone does not show it); handed to the
worker, it waits here instead, where the bound and the count hold.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Generic, TypeVar

log = logging.getLogger(__name__)
T = TypeVar("T")
MIN_GAP_S = 100e-6  # a message heard sooner after the caller's previous one was waiting
MAX_INLINE_LOAD = 0.75  # share of the time handling above which callers only queue
LOAD_WINDOW_S = 0.05  # the load's time constant: the share of about the last 50 ms busy
_LOAD_WINDOW_NS = LOAD_WINDOW_S * 1e9


class Inbox(Generic[T]):
    """``put(item)`` from any thread; ``handle(item)`` runs on the worker thread, oldest first.
    ``offer(item)`` handles it on the calling thread instead when that keeps the order, the
    caller is not behind and the load is below ``max_inline_load`` (see the module notes).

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
        min_gap_s: float = MIN_GAP_S,
        max_inline_load: float = MAX_INLINE_LOAD,
    ) -> None:
        if capacity < 1:
            raise ValueError(f"an inbox holds at least 1 item, not {capacity}")
        self.capacity = capacity
        self._handle = handle
        self._on_drop = on_drop
        self._items: collections.deque[T] = collections.deque()
        self._ready = threading.Condition(threading.Lock())
        self._closed = False
        self._busy = False  # an item is being handled, by the worker or a caller of offer
        self._min_gap_ns = round(min_gap_s * 1e9)
        self._offered_end_ns = -(2**62)  # when the last item handled by a caller ended
        self.max_inline_load = max_inline_load
        self._busy_ns = 0.0  # time spent handling, weighted by exp(-age / window)
        self._busy_at_ns = time.monotonic_ns()  # the moment _busy_ns is weighted to
        self.high_water = 0
        self.handled_by_callers = 0
        self._worker = threading.Thread(target=self._work, name=name, daemon=True)
        self._worker.start()

    def __len__(self) -> int:
        return len(self._items)

    @property
    def load(self) -> float:
        """The share of the recent time spent handling items, 0 to 1: each moment of the past
        weighs ``exp(-age / LOAD_WINDOW_S)`` (an item being handled counts once it ends)."""
        with self._ready:
            return self._load(time.monotonic_ns())

    def _load(self, now_ns: int) -> float:
        return self._weighted_busy_ns(now_ns) / _LOAD_WINDOW_NS

    def _weighted_busy_ns(self, now_ns: int) -> float:
        return self._busy_ns * math.exp(-max(now_ns - self._busy_at_ns, 0) / _LOAD_WINDOW_NS)

    def _handled(self, began_ns: int) -> int:
        """Add the handling from ``began_ns`` to now to the load; returns now."""
        now_ns = time.monotonic_ns()
        spent_ns = max(now_ns - began_ns, 0)
        # exactly that interval's weight: the integral of exp(-age / window) over it
        self._busy_ns = self._weighted_busy_ns(now_ns) + _LOAD_WINDOW_NS * -math.expm1(
            -spent_ns / _LOAD_WINDOW_NS
        )
        self._busy_at_ns = now_ns
        return now_ns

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

    def offer(self, item: T) -> None:
        """Handle ``item`` now, on this thread, when nothing is waiting or being handled, this
        thread's previous item ended at least ``min_gap_s`` ago and the load is at most
        ``max_inline_load``; else :meth:`put` it."""
        with self._ready:
            now_ns = time.monotonic_ns()
            run = (
                not self._closed
                and not self._busy
                and not self._items
                and now_ns - self._offered_end_ns >= self._min_gap_ns
                and self._load(now_ns) <= self.max_inline_load
            )
            if run:
                self._busy = True
        if not run:
            self.put(item)
            return
        try:
            self._handle(item)
        except Exception:  # the handler counts its own failures
            log.exception("inbox handler failed")
        finally:
            with self._ready:
                self._busy = False
                self.handled_by_callers += 1
                self._offered_end_ns = self._handled(now_ns)
                if self._items or self._closed:
                    self._ready.notify()

    def idle(self) -> bool:
        """Nothing waiting and nothing being handled."""
        with self._ready:
            return not self._items and not self._busy

    def _work(self) -> None:
        while True:
            with self._ready:
                # A caller of offer may be handling one: the next waits for it, in order.
                while self._busy or (not self._items and not self._closed):
                    self._ready.wait()
                if not self._items:
                    return
                item = self._items.popleft()
                self._busy = True
            began_ns = time.monotonic_ns()
            try:
                self._handle(item)
            except Exception:  # the handler counts its own failures; the worker lives on
                log.exception("inbox handler failed")
            finally:
                with self._ready:
                    self._busy = False
                    self._handled(began_ns)

    def close(self, timeout_s: float = 10.0) -> None:
        """Handle what is waiting, then end the worker (idempotent)."""
        with self._ready:
            self._closed = True
            self._ready.notify()
        self._worker.join(timeout_s)
