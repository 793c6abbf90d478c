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

Nor does it while the node is loaded: the inbox keeps a running estimate of the share of the
time spent handling (:attr:`Inbox.load`: the mean handling time over the mean time between
arrivals, over the last some twenty messages) and above ``max_inline_load`` every message
goes to the worker. A caller that handles what it hears does not hear the next message until
it is done, so where messages come faster than they are handled the backlog would build up in
the network's buffers, unseen, unbounded and uncounted (on a slow machine the next waiting
message can take longer than ``min_gap_s`` to be delivered, so the gap alone does not show
it); handed to the worker, it waits here instead, where the bound and the count hold.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from typing import Generic, TypeVar

log = logging.getLogger(__name__)
T = TypeVar("T")
MIN_GAP_S = 100e-6  # a message heard sooner after the caller's previous one was waiting
MAX_INLINE_LOAD = 0.75  # share of the time handling above which callers only queue
LOAD_WEIGHT = 0.05  # weight of the newest message in the load's running means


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
        self._arrived_ns: int | None = None  # monotonic time the last item came
        self._mean_gap_ns: float | None = None  # running mean of the time between arrivals
        self._mean_busy_ns: float | None = None  # running mean of an item's handling time
        self.high_water = 0
        self.handled_by_callers = 0
        self._worker = threading.Thread(target=self._work, name=name, daemon=True)
        self._worker.start()

    def __len__(self) -> int:
        return len(self._items)

    @property
    def load(self) -> float:
        """The share of the time spent handling items, from running means over the last some
        twenty: mean handling time over mean time between arrivals (0 until both are known;
        above 1 when items come faster than they are handled)."""
        with self._ready:
            return self._load()

    def _load(self) -> float:
        if not self._mean_gap_ns or self._mean_busy_ns is None:
            return 0.0
        return self._mean_busy_ns / self._mean_gap_ns

    def _arrive(self, now_ns: int) -> None:
        if self._arrived_ns is not None:
            self._mean_gap_ns = _mean(self._mean_gap_ns, now_ns - self._arrived_ns)
        self._arrived_ns = now_ns

    def _handled(self, began_ns: int) -> int:
        now_ns = time.monotonic_ns()
        self._mean_busy_ns = _mean(self._mean_busy_ns, now_ns - began_ns)
        return now_ns

    def put(self, item: T) -> None:
        """Queue ``item``; drop the oldest waiting one if full (told to ``on_drop``)."""
        self._queue(item, time.monotonic_ns())

    def _queue(self, item: T, arrived_ns: int | None) -> None:
        dropped = None
        with self._ready:
            if arrived_ns is not None:
                self._arrive(arrived_ns)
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
                and self._load() <= self.max_inline_load
            )
            self._arrive(now_ns)
            if run:
                self._busy = True
        if not run:
            self._queue(item, None)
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


def _mean(mean: float | None, value: float) -> float:
    """A running (exponentially weighted) mean with ``value`` added; the first value as is."""
    return float(value) if mean is None else mean + LOAD_WEIGHT * (value - mean)
