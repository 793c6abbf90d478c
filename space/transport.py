"""Publish/subscribe/query transport: the one module that talks to Zenoh.

Nodes take a :class:`Transport` as a parameter. :class:`ZenohTransport` (made by
:func:`open_transport` from the room config's :class:`~space.config.ZenohSettings`) is the real
network; :class:`LocalBus` delivers in-process and synchronously with the same key-expression
semantics (``*`` one chunk, ``**`` any number, intersection as computed by ``zenoh.KeyExpr``), so
tests and single-process runs drive nodes without sockets.

Semantics shared by both: ``publish`` sends bytes on a concrete or wildcard key to every
subscriber whose key expression intersects it; ``get`` asks every queryable whose key expression
intersects the selector and returns all their replies (no consolidation); a handler may return
everything it has, and replies on keys outside the query are left out (so one handler serves
both ``robots/*/position`` and ``robots/alpha/position``). A callback or handler that raises is
logged (the first, 10th, 100th, ... time per subscription) and counted in ``callback_errors``;
the subscription lives on. Publishers are declared once per key and cached, so publishing
costs microseconds (Zenoh batches only while its queue is busy, so latency stays low).

``wait_for_subscribers(key, timeout_s)`` tells whether anyone subscribes to ``key``: a Zenoh
session learns of remote subscribers some time after it opens (the router tells it), so a node
whose first message matters waits on it before that message. The local bus knows its
subscribers at once and answers without waiting.

Every Zenoh session stamps what it publishes (Zenoh's hybrid logical clock: the publishing
machine's wall clock, ns since the UNIX epoch, made unique per session), and
``subscribe_timed`` hands each message's publication time to its callback (None for a sample
that carries none); the local bus gives the wall time of ``publish``. Subscribers use it for
latency and ordering without a field in the message.
"""

from __future__ import annotations

import json
import logging
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, Self

import zenoh

from space.config import ZenohSettings
from space.errors import SpaceError
from space.runtime import sparse
from space.security import SessionSecurity

log = logging.getLogger(__name__)

Callback = Callable[[str, bytes], None]
TimedCallback = Callable[[str, bytes, int | None], None]
"""(key, payload, publication time in ns since the UNIX epoch, or None)."""
Handler = Callable[[str], list[tuple[str, bytes]]]
_RUST_LOCATION = re.compile(r"\s+at\s+\S+\.rs:\d+\.?")
_log_initialised = False
REFUSALS_LOG = "error,zenoh_link_tls=warn"  # a secure session logs the TLS links it refuses


class TransportError(SpaceError):
    """A session cannot be opened, or a key expression is invalid."""


class Closeable(Protocol):
    def close(self) -> None: ...


class Transport(Protocol):
    """What nodes need from the network."""

    def publish(self, key: str, payload: bytes) -> None: ...

    def subscribe(self, key_expr: str, callback: Callback, *, inline: bool = False) -> Closeable:
        """Call ``callback(key, payload)`` for each message on ``key_expr``; ``inline``: on
        the thread that receives it (the callback must return at once: hand the message to a
        thread of its own), not on a thread of the subscriber's own."""
        ...

    def subscribe_timed(self, key_expr: str, callback: TimedCallback) -> Closeable: ...

    def declare_queryable(self, key_expr: str, handler: Handler) -> Closeable: ...

    def get(self, selector: str, timeout_s: float = 1.0) -> list[tuple[str, bytes]]: ...

    def wait_for_subscribers(
        self, key: str, timeout_s: float, *, stop: threading.Event | None = None
    ) -> bool: ...

    def close(self) -> None: ...


def _clean(error: BaseException) -> str:
    """A Zenoh error as one line, without the Rust source locations."""
    return " ".join(_RUST_LOCATION.sub("", str(error)).split()).rstrip(". ")


def as_key_expr(text: str) -> zenoh.KeyExpr:
    """``text`` as a canonical Zenoh key expression; TransportError naming it otherwise."""
    try:
        return zenoh.KeyExpr(text)
    except (zenoh.ZError, TypeError) as exc:
        raise TransportError(f"invalid key expression {text!r}: {_clean(exc)}") from None


def _split_selector(selector: str) -> zenoh.KeyExpr:
    return as_key_expr(selector.split("?", 1)[0])


class _Handle:
    """A subscription or queryable; ``close()`` is idempotent."""

    def __init__(self, close: Callable[[], None]) -> None:
        self._close: Callable[[], None] | None = close

    def close(self) -> None:
        close, self._close = self._close, None
        if close is not None:
            close()

    def __enter__(self) -> _Handle:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _Guard:
    """Runs user code for one subscription/queryable; errors are logged sparsely and counted."""

    def __init__(self, owner: _Base, what: str) -> None:
        self.owner = owner
        self.what = what
        self.errors = 0

    def failed(self, exc: BaseException) -> None:
        self.errors += 1
        self.owner.callback_errors += 1
        if sparse(self.errors):
            name = type(exc).__name__
            log.warning("%s raised %s: %s (%d so far)", self.what, name, exc, self.errors)


class _Base:
    """Shared by both transports: the error counter and use as a context manager."""

    callback_errors: int = 0

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:  # overridden
        pass


# ----------------------------------------------------------------------------- in-process


class LocalBus(_Base):
    """In-process transport: ``publish`` calls matching subscribers synchronously, in the
    publisher's thread, in subscription order; ``get`` calls matching queryables in turn."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subscribers: list[tuple[zenoh.KeyExpr, TimedCallback, _Guard]] = []
        self._queryables: list[tuple[zenoh.KeyExpr, Handler, _Guard]] = []
        self._keys: dict[str, zenoh.KeyExpr] = {}
        self.callback_errors = 0
        self.closed = False

    def _key(self, text: str) -> zenoh.KeyExpr:
        ke = self._keys.get(text)
        if ke is None:
            ke = self._keys[text] = as_key_expr(text)
        return ke

    def _check_open(self) -> None:
        if self.closed:
            raise TransportError("the local bus is closed")

    def publish(self, key: str, payload: bytes) -> None:
        self._check_open()
        ke = self._key(key)
        published_ns = time.time_ns()
        for sub_ke, callback, guard in list(self._subscribers):
            if sub_ke.intersects(ke):
                try:
                    callback(key, bytes(payload), published_ns)
                except Exception as exc:
                    guard.failed(exc)

    def wait_for_subscribers(
        self, key: str, timeout_s: float, *, stop: threading.Event | None = None
    ) -> bool:
        """Whether a subscriber's key expression intersects ``key`` now. Never waits:
        delivery is synchronous and in-process, so a subscriber not here yet is not one
        that is known elsewhere and on its way (``timeout_s`` and ``stop`` are ignored)."""
        self._check_open()
        ke = self._key(key)
        return any(sub_ke.intersects(ke) for sub_ke, _, _ in list(self._subscribers))

    def _add(self, table: list, entry: tuple) -> _Handle:
        with self._lock:
            table.append(entry)

        def remove() -> None:
            with self._lock:
                if entry in table:
                    table.remove(entry)

        return _Handle(remove)

    def subscribe(self, key_expr: str, callback: Callback, *, inline: bool = False) -> _Handle:
        return self.subscribe_timed(key_expr, lambda key, payload, _: callback(key, payload))

    def subscribe_timed(self, key_expr: str, callback: TimedCallback) -> _Handle:
        self._check_open()
        guard = _Guard(self, f"subscriber callback on {key_expr}")
        return self._add(self._subscribers, (self._key(key_expr), callback, guard))

    def declare_queryable(self, key_expr: str, handler: Handler) -> _Handle:
        self._check_open()
        guard = _Guard(self, f"queryable handler on {key_expr}")
        return self._add(self._queryables, (self._key(key_expr), handler, guard))

    def get(self, selector: str, timeout_s: float = 1.0) -> list[tuple[str, bytes]]:
        self._check_open()
        query_ke = _split_selector(selector)
        replies: list[tuple[str, bytes]] = []
        for q_ke, handler, guard in list(self._queryables):
            if not q_ke.intersects(query_ke):
                continue
            try:
                for key, payload in handler(selector):
                    if self._key(key).intersects(query_ke):
                        replies.append((key, bytes(payload)))
            except Exception as exc:
                guard.failed(exc)
        return replies

    def close(self) -> None:
        with self._lock:
            self.closed = True
            self._subscribers.clear()
            self._queryables.clear()


# ----------------------------------------------------------------------------- Zenoh


def zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """The Zenoh session configuration for ``settings`` (listen endpoints are always set
    explicitly, so a session never falls back to listening on every interface)."""
    try:
        conf = (
            zenoh.Config.from_file(str(settings.config_file))
            if settings.config_file
            else zenoh.Config()
        )
        conf.insert_json5("mode", json.dumps(settings.mode))
        conf.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
        conf.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(settings.multicast_scouting))
        conf.insert_json5("scouting/gossip/enabled", json.dumps(settings.gossip))
        conf.insert_json5("timestamping/enabled", "true")
        if not settings.config_file:
            # Zenoh would map a 16 MB shared-memory pool per session for messages over 3 kB
            # (its transport optimisation): resident memory that a flood of large payloads
            # fills and never gives back. Nodes talk over the router's links instead.
            conf.insert_json5("transport/shared_memory/enabled", "false")
        if settings.connect_timeout_s is not None:
            timeout_ms = round(settings.connect_timeout_s * 1000)
            conf.insert_json5("connect/timeout_ms", json.dumps(timeout_ms))
            conf.insert_json5("connect/exit_on_failure", "true")
        _insert_retry(conf, settings)
    except zenoh.ZError as exc:
        source = f" from {settings.config_file}" if settings.config_file else ""
        raise TransportError(f"zenoh configuration{source}: {_clean(exc)}") from None
    return conf


def secure_config(conf: zenoh.Config, security: SessionSecurity) -> zenoh.Config:
    """``conf`` with mutual TLS on (and, for a router, its access control): the session
    accepts and opens ``tls/`` links only, proves itself with its own key and certificate
    both ways, and trusts only certificates signed by the room's CA."""
    files = security.files
    tls: dict[str, object] = {
        "root_ca_certificate": str(files.ca),
        "enable_mtls": security.client_certificate,
        "verify_name_on_connect": True,
        "close_link_on_expiration": True,
    }
    if security.client_certificate:
        tls.update({
            "listen_private_key": str(files.key),
            "listen_certificate": str(files.certificate),
            "connect_private_key": str(files.key),
            "connect_certificate": str(files.certificate),
        })  # fmt: skip
    try:
        conf.insert_json5("transport/link/tls", json.dumps(tls))
        conf.insert_json5("transport/link/protocols", json.dumps(["tls"]))
        if security.acl is not None:
            conf.insert_json5("access_control", json.dumps(security.acl))
    except zenoh.ZError as exc:
        raise TransportError(f"zenoh TLS configuration: {_clean(exc)}") from None
    return conf


def _insert_retry(conf: zenoh.Config, settings: ZenohSettings) -> None:
    """Zenoh's connect retry backoff from ``reconnect_initial_s`` and ``reconnect_max_s``
    (either alone sets both when the other would be out of order with Zenoh's defaults)."""
    initial_s, max_s = settings.reconnect_initial_s, settings.reconnect_max_s
    if initial_s is None and max_s is None:
        return
    if initial_s is None:
        initial_s = min(1.0, max_s)
    if max_s is None:
        max_s = max(4.0, initial_s)
    retry = {
        "period_init_ms": max(1, round(initial_s * 1000)),
        "period_max_ms": max(1, round(max_s * 1000)),
        "period_increase_factor": 2.0,
    }
    conf.insert_json5("connect/retry", json.dumps(retry))


def _describe(settings: ZenohSettings) -> str:
    parts = [f"zenoh {settings.mode}"]
    if settings.listen:
        parts.append(f"listening on {', '.join(settings.listen)}")
    if settings.connect:
        parts.append(f"connecting to {', '.join(settings.connect)}")
    return " ".join(parts)


def open_transport(
    settings: ZenohSettings, security: SessionSecurity | None = None
) -> ZenohTransport:
    """Open a Zenoh session; TransportError with one line (e.g. no router at the connect
    endpoints, a listen port already in use) if it cannot be opened. With ``security``
    (:func:`space.security.session_security`), the session uses mutual TLS only
    (:func:`secure_config`); a router's log then also shows each link it refuses (a TLS
    handshake without a valid certificate of the room's CA), one warning line each."""
    global _log_initialised
    if not _log_initialised:
        zenoh.init_log_from_env_or("error" if security is None else REFUSALS_LOG)
        _log_initialised = True
    conf = zenoh_config(settings)
    if security is not None:
        conf = secure_config(conf, security)
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        raise TransportError(f"{_describe(settings)}: {_clean(exc)}") from None
    return ZenohTransport(session, settings)


class ZenohTransport(_Base):
    """A Zenoh session. Callbacks and queryable handlers run on Zenoh's threads."""

    def __init__(self, session: zenoh.Session, settings: ZenohSettings) -> None:
        self.session = session
        self.settings = settings
        self.callback_errors = 0
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._handles: list[_Handle] = []
        self._lock = threading.Lock()

    def _publisher(self, key: str) -> zenoh.Publisher:
        with self._lock:
            publisher = self._publishers.get(key)
            if publisher is None:
                ke = as_key_expr(key)
                # Zenoh's batching, not express: it holds a message only while the link's
                # queue is busy. An express message takes a batch to itself, and the queue
                # holds a few: in bursts of six (a hall observation's positions; 1000 bursts,
                # 2.5 ms apart, to a subscriber in another process) each express put took
                # three times as long (p50 76-94 us, against 23-32), 49 and 1255 of the 6000
                # were dropped (none batched), and on a quiet machine none arrived sooner
                # (the first of six at p50 0.80 and 0.83 ms, against 0.69 and 0.83).
                publisher = self.session.declare_publisher(
                    ke, encoding=zenoh.Encoding.APPLICATION_JSON
                )
                self._publishers[key] = publisher
            return publisher

    def publish(self, key: str, payload: bytes) -> None:
        publisher = self._publishers.get(key) or self._publisher(key)
        publisher.put(payload)

    def wait_for_subscribers(
        self, key: str, timeout_s: float, *, stop: threading.Event | None = None
    ) -> bool:
        """Declare (and cache) the publisher for ``key`` and wait up to ``timeout_s`` seconds
        until Zenoh reports a subscriber matching it; True once one does, False at the
        timeout or, within a tenth of a second, once ``stop`` is set. A message published
        after True is routed to that subscriber."""
        publisher = self._publishers.get(key) or self._publisher(key)
        if publisher.matching_status.matching:
            return True
        matched = threading.Event()

        def on_status(status: zenoh.MatchingStatus) -> None:
            if status.matching:
                matched.set()

        listener = publisher.declare_matching_listener(on_status)
        try:
            # A change between the first look and the listener's declaration is not notified.
            if publisher.matching_status.matching:
                return True
            deadline = time.monotonic() + timeout_s
            while not (stop is not None and stop.is_set()):
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                if matched.wait(left if stop is None else min(left, 0.1)):
                    return True
            return matched.is_set()
        finally:
            listener.undeclare()

    def _keep(self, entity: zenoh.Subscriber | zenoh.Queryable) -> _Handle:
        def undeclare() -> None:
            if not self.session.is_closed():
                entity.undeclare()

        handle = _Handle(undeclare)
        self._handles.append(handle)
        return handle

    def subscribe(self, key_expr: str, callback: Callback, *, inline: bool = False) -> _Handle:
        def deliver(sample: zenoh.Sample) -> None:
            callback(str(sample.key_expr), sample.payload.to_bytes())

        return self._subscribe(key_expr, deliver, inline=inline)

    def subscribe_timed(self, key_expr: str, callback: TimedCallback) -> _Handle:
        def deliver(sample: zenoh.Sample) -> None:
            stamp = sample.timestamp
            published_ns = None if stamp is None else stamp.get_time_as_ntp64().as_nanos()
            callback(str(sample.key_expr), sample.payload.to_bytes(), published_ns)

        return self._subscribe(key_expr, deliver)

    def _subscribe(
        self, key_expr: str, deliver: Callable[[zenoh.Sample], None], *, inline: bool = False
    ) -> _Handle:
        guard = _Guard(self, f"subscriber callback on {key_expr}")

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                deliver(sample)
            except Exception as exc:
                guard.failed(exc)

        ke = as_key_expr(key_expr)
        # Zenoh's Python binding runs a callback on a thread of its own, fed from the network
        # thread, unless told otherwise ("indirect"): one thread hop more per message.
        handler = zenoh.handlers.Callback(on_sample, indirect=not inline)
        return self._keep(self.session.declare_subscriber(ke, handler))

    def declare_queryable(self, key_expr: str, handler: Handler) -> _Handle:
        guard = _Guard(self, f"queryable handler on {key_expr}")

        def on_query(query: zenoh.Query) -> None:
            try:
                query_ke = query.key_expr
                for key, payload in handler(str(query.selector)):
                    if query_ke.intersects(as_key_expr(key)):
                        query.reply(key, payload, encoding=zenoh.Encoding.APPLICATION_JSON)
            except Exception as exc:
                guard.failed(exc)
            finally:
                query.drop()

        ke = as_key_expr(key_expr)
        return self._keep(self.session.declare_queryable(ke, on_query))

    def get(self, selector: str, timeout_s: float = 1.0) -> list[tuple[str, bytes]]:
        _split_selector(selector)
        replies = self.session.get(
            selector,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=timeout_s,
        )
        out = []
        for reply in replies:
            sample = reply.ok
            if sample is not None:
                out.append((str(sample.key_expr), sample.payload.to_bytes()))
        return out

    def close(self) -> None:
        if self.session.is_closed():
            return
        for handle in self._handles:
            handle.close()
        with self._lock:
            for publisher in self._publishers.values():
                publisher.undeclare()
            self._publishers.clear()
        self.session.close()


# ----------------------------------------------------------------------------- raw Zenoh extras
# For peers that speak another protocol on Zenoh (rmw_zenoh): plain-bytes publications with an
# attachment, liveliness tokens, the session's id. Zenoh sessions only.

AttachedCallback = Callable[[str, bytes, bytes | None, int | None], None]
"""(key, payload, attachment or None, publication time in ns or None)."""


def _session(transport: Transport) -> zenoh.Session:
    if not isinstance(transport, ZenohTransport):
        raise TransportError("this needs a Zenoh session (not the in-process bus)")
    return transport.session


def session_id(transport: Transport) -> str:
    """The Zenoh session's id as hex text (as Zenoh prints it)."""
    return str(_session(transport).info.zid())


def declare_token(transport: Transport, key: str) -> _Handle:
    """A liveliness token on ``key``, alive until closed (or the session ends)."""
    session = _session(transport)
    token = session.liveliness().declare_token(as_key_expr(key))

    def undeclare() -> None:
        if not session.is_closed():
            token.undeclare()

    return _Handle(undeclare)


def liveliness_keys(transport: Transport, key_expr: str, timeout_s: float = 1.0) -> list[str]:
    """The keys of the live tokens intersecting ``key_expr``."""
    replies = _session(transport).liveliness().get(as_key_expr(key_expr), timeout=timeout_s)
    return [str(reply.ok.key_expr) for reply in replies if reply.ok is not None]


@dataclass
class AttachedPublisher:
    """Publishes plain bytes (Zenoh's default encoding) on one key, each with an attachment."""

    transport: Transport
    key: str
    express: bool = True
    _publisher: zenoh.Publisher | None = None

    def put(self, payload: bytes, attachment: bytes) -> None:
        if self._publisher is None:
            session = _session(self.transport)
            self._publisher = session.declare_publisher(as_key_expr(self.key), express=self.express)
        self._publisher.put(payload, attachment=attachment)

    def close(self) -> None:
        publisher, self._publisher = self._publisher, None
        if publisher is not None and not _session(self.transport).is_closed():
            publisher.undeclare()


def subscribe_attached(transport: Transport, key_expr: str, callback: AttachedCallback) -> _Handle:
    """Subscribe, handing each sample's attachment and publication time to ``callback``."""
    _session(transport)

    def deliver(sample: zenoh.Sample) -> None:
        stamp = sample.timestamp
        published_ns = None if stamp is None else stamp.get_time_as_ntp64().as_nanos()
        extra = sample.attachment
        callback(
            str(sample.key_expr),
            sample.payload.to_bytes(),
            None if extra is None else extra.to_bytes(),
            published_ns,
        )

    return transport._subscribe(key_expr, deliver)  # type: ignore[attr-defined]
