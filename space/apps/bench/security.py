"""``space bench security``: what a secure room's router lets through, and what TLS costs.

Everything runs as real processes and real Zenoh sessions on loopback: a router (``space
router``) of the example room with ``[security]`` on (mutual TLS only, the access control
generated from the room), keys made for the run by ``space.credentials``, and a subscriber
(the recorder's identity, which hears ``space/<room>/**``) counting every message that gets
through. Each attempt is repeated ``attempts`` times:

- **sessions** that must not join: plain TCP to the router's port, TLS without a client
  certificate, TLS with a certificate of another CA, TLS with an expired certificate of the
  room's own CA (the nodes' own start-up check would refuse the last two; the bench opens the
  sessions past it, as an intruder's program would);
- **messages** that must not be delivered, from sessions that did join: a camera's credentials
  putting on another camera's observations, status and preview, on a robot's position, on the
  fusion status and on the simulated clock (its session hears of the subscribers, so the puts
  go out and the router drops them); a client's and the recorder's putting anything (their
  sessions hear of no subscriber, so Zenoh does not even send these); a camera asking for
  positions;
- **legitimate flows**, which must all arrive: a camera's observations and status (at the
  fusion node's identity and the recorder), positions (at a client), the positions queryable
  (a client's query), the simulated clock (grant and wait);
- **latency**: synthetic observations of the example room's four cameras, each camera's from a
  session of its own, through the real fusion node (``nodes.fusion``) to a client, once over
  plain TCP and once over mutual TLS with the access control, in the same run: observation
  published -> position published (the position's Zenoh timestamp) and -> received, p50/p99
  after the first second, and the RMS error of the received, identity-bound positions from
  two or more cameras against the true trajectories (the accuracy the room keeps with
  security on). As in ``space bench fusion``, the router, the fusion node and the bench's own
  sessions run under ``SCHED_FIFO`` where that is permitted (the result says which).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from space.acl import room_identities
from space.apps.bench.fusion_latency import (
    LATENCY_PRIORITY,
    _end,
    _percentiles_ms,
    _publish_paced,
    _spawn,
)
from space.apps.bench.fusion_scoring import robot_truth
from space.apps.bench.fusion_synthetic import (
    SYNTHETIC_START_S,
    synthetic_observations,
    synthetic_room,
)
from space.apps.keys import router_hosts
from space.apps.replay import code_period_ns
from space.config import (
    EXAMPLE_ROOM,
    RoomConfig,
    SecuritySettings,
    ZenohSettings,
    dump_room,
    load_room,
)
from space.credentials import (
    common_name_of,
    identity,
    init_folder,
    issue,
    load_ca,
    node_files,
    write_node,
)
from space.errors import SpaceError
from space.fusion.step import camera_models
from space.messages import (
    Observation,
    Position,
    all_positions_key,
    camera_status_key,
    clock_grant_key,
    clock_wait_key,
    decode,
    fusion_status_key,
    observations_key,
    position_key,
    preview_key,
    room_key,
    truth_key,
)
from space.processes import free_port
from space.realtime import current_scheduling, realtime_priority
from space.security import SessionSecurity, session_security
from space.transport import Transport, TransportError, open_transport

CLIENT = "bench"
MARK = b"bench-security "
PROBE = b"bench-security-probe"
SETTLE_S = 0.5  # declarations reach the router and the sessions that need them
WARMUP_S = 1.0  # latency counts from this far into a leg's traffic
MATCH_S = 10.0  # how long a publisher may wait to hear of its subscribers (a loaded machine)


def _room(base: RoomConfig, folder: Path, endpoint: str, secure: bool) -> RoomConfig:
    """``base`` as the bench runs it: every node a client of the router at ``endpoint``."""
    room = dataclasses.replace(
        base,
        zenoh=ZenohSettings(mode="client", connect=(endpoint,), connect_timeout_s=10.0),
        router=ZenohSettings(mode="router", listen=(endpoint,)),
        security=SecuritySettings(True, folder / "keys", (CLIENT,))
        if secure
        else SecuritySettings(),
    )
    name = "secure-room.toml" if secure else "plain-room.toml"
    return load_room(dump_room(room, folder / name))


class Router:
    """``space router`` for ``room`` in its own process, up once it says where it listens;
    its threads under ``SCHED_FIFO`` at ``priority`` (0: normal scheduling)."""

    def __init__(self, room: RoomConfig, priority: int = 0) -> None:
        self.proc = _spawn(["-m", "space.nodes.router", "--config", str(room.path),
                            "--realtime-priority", str(priority)])  # fmt: skip
        line = self.proc.stdout.readline()
        if not line.startswith("router of room"):
            _end(self.proc)
            raise SpaceError(f"bench security: the router did not start: {self.proc.stderr.read()}")
        self.line = line.strip()

    def stop(self) -> str:
        """Stop it; what it logged after its first line (Zenoh logs the links it refused on
        standard output)."""
        _end(self.proc)
        return self.proc.stdout.read() + self.proc.stderr.read()


def _session(room: RoomConfig, ident: str) -> Transport:
    return open_transport(room.zenoh, session_security(room, ident))


class Tally:
    """The subscriber counting what gets through: every message on ``space/<room>/**`` that
    carries the bench's mark, by its label."""

    def __init__(self, transport: Transport, room: str) -> None:
        self.lock = threading.Lock()
        self.counts: Counter[str] = Counter()
        self.handle = transport.subscribe(room_key(room), self.on_message)

    def on_message(self, key: str, payload: bytes) -> None:
        if payload.startswith(MARK):
            with self.lock:
                self.counts[payload[len(MARK) :].split(b" ")[0].decode()] += 1

    def count(self, label: str) -> int:
        with self.lock:
            return self.counts[label]


# ----------------------------------------------------------------------------- sessions


def intruder_credentials(room: RoomConfig, folder: Path) -> dict[str, SessionSecurity]:
    """The sessions that must not join, by category, with files made for them."""
    ca = room.security.credentials / "ca.pem"
    cam = identity("camera", room.camera_ids[0])
    other = folder / "other-ca"
    init_folder(other, room.room, [(cam, ())])
    stolen = node_files(other, cam)
    expired_dir = folder / "expired"
    expired_dir.mkdir()
    ca_key, ca_cert = load_ca(room.security.credentials)
    start = dt.datetime.now(dt.UTC) - dt.timedelta(days=30)
    cn = common_name_of(cam, room.room)
    write_node(expired_dir, cam, *issue(ca_key, ca_cert, cn, not_before=start, days=1))
    expired = node_files(expired_dir, cam)
    own = node_files(room.security.credentials, cam)
    return {
        "tls_without_client_certificate": SessionSecurity(own, client_certificate=False),
        "tls_certificate_of_another_ca": SessionSecurity(dataclasses.replace(stolen, ca=ca)),
        "tls_expired_certificate": SessionSecurity(dataclasses.replace(expired, ca=ca)),
    }


def _attempt(settings: ZenohSettings, security: SessionSecurity | None, label: str,
             room: str) -> bool:  # fmt: skip
    """Try to open a session; True if it joined (it then tries to publish)."""
    try:
        transport = open_transport(settings, security)
    except TransportError:
        return False
    with transport:
        transport.publish(position_key(room, "alpha"), MARK + label.encode())
        time.sleep(0.05)
    return True


def run_sessions(room: RoomConfig, folder: Path, counter: Tally, attempts: int) -> dict:
    """Sessions that must not join: category -> attempts, joined, messages delivered."""
    endpoint = room.zenoh.connect[0]
    plain = ZenohSettings(mode="client", connect=("tcp/" + endpoint.split("/", 1)[1],))
    tls = ZenohSettings(mode="client", connect=(endpoint,))
    cases: dict[str, tuple[ZenohSettings, SessionSecurity | None]] = {"plain_tcp": (plain, None)}
    cases.update({k: (tls, s) for k, s in intruder_credentials(room, folder).items()})
    out = {}
    for label, (settings, security) in cases.items():
        joined = sum(_attempt(settings, security, label, room.room) for _ in range(attempts))
        out[label] = {"attempts": attempts, "joined": joined}
    time.sleep(SETTLE_S)
    for label in out:
        out[label]["delivered"] = counter.count(label)
    return out


# ----------------------------------------------------------------------------- messages


def _forgeries(room: RoomConfig) -> list[tuple[str, str, str]]:
    """(label, identity, key) of every put that must not be delivered."""
    r = room.room
    cam, other = room.camera_ids[0], room.camera_ids[1]
    as_cam = identity("camera", cam)
    out = [
        ("camera_on_other_camera_observations", as_cam, observations_key(r, other)),
        ("camera_on_other_camera_status", as_cam, camera_status_key(r, other)),
        ("camera_on_other_camera_preview", as_cam, preview_key(r, other)),
        ("camera_on_position", as_cam, position_key(r, "alpha")),
        ("camera_on_fusion_status", as_cam, fusion_status_key(r)),
        ("camera_on_truth", as_cam, truth_key(r)),
    ]
    for who in (identity("client", CLIENT), "recorder"):
        name = who.split(":")[0]
        out += [
            (f"{name}_on_position", who, position_key(r, "alpha")),
            (f"{name}_on_observations", who, observations_key(r, cam)),
            (f"{name}_on_fusion_status", who, fusion_status_key(r)),
        ]
    return out


class _Heard:
    """Counts marked messages on ``key`` heard by ``transport``; ``probed`` is set when a
    probe (not counted) arrives, which shows the route to this subscriber is in place."""

    def __init__(self, transport: Transport, key: str) -> None:
        self.count = 0
        self.probed = threading.Event()
        transport.subscribe(key, self._on_message)

    def _on_message(self, key: str, payload: bytes) -> None:
        if payload.startswith(MARK):
            self.count += 1
        elif payload == PROBE:
            self.probed.set()

    def __call__(self) -> int:
        return self.count


def _until_routed(publisher: Transport, key: str, listener: _Heard) -> None:
    """Probe ``key`` until ``listener`` hears one: a subscription just declared reaches the
    router some time after other subscribers of the key are already known to the publisher."""
    deadline = time.monotonic() + MATCH_S
    while not listener.probed.is_set():
        if time.monotonic() > deadline:
            raise SpaceError(f"bench security: no route from the publisher of {key} in {MATCH_S} s")
        publisher.publish(key, PROBE)
        listener.probed.wait(0.2)


def run_messages(room: RoomConfig, sessions: dict[str, Transport], counter: Tally,
                 attempts: int) -> dict:  # fmt: skip
    """Puts and queries that must not get through, from sessions that joined."""
    r = room.room
    out: dict[str, dict[str, int]] = {}
    forged = _forgeries(room)
    grant_heard = _Heard(sessions[identity("camera", room.camera_ids[1])], clock_grant_key(r))
    forged.append(("camera_on_clock_grant", identity("camera", room.camera_ids[0]),
                   clock_grant_key(r)))  # fmt: skip
    time.sleep(SETTLE_S)
    for label, who, key in forged:
        # A camera hears of the subscribers (the counter's, cam1's grant), so its forged puts
        # do go out, to be dropped by the router; the recorder's and a client's sessions hear
        # of none, and Zenoh does not even send theirs.
        if who.startswith("camera:"):
            sessions[who].wait_for_subscribers(key, MATCH_S)
        for _ in range(attempts):
            sessions[who].publish(key, MARK + label.encode())
    replies = sum(
        len(sessions[identity("camera", room.camera_ids[0])].get(all_positions_key(r), 0.2))
        for _ in range(attempts)
    )
    time.sleep(SETTLE_S)
    for label, _, _ in forged:
        out[label] = {"attempts": attempts, "delivered": counter.count(label)}
    out["camera_on_clock_grant"]["delivered"] = grant_heard()
    out["camera_query_positions"] = {"attempts": attempts, "delivered": replies}
    return out


def run_legitimate(room: RoomConfig, sessions: dict[str, Transport], counter: Tally,
                   attempts: int) -> dict:  # fmt: skip
    """The room's own flows, each ``attempts`` times: how many arrived."""
    r = room.room
    cam = room.camera_ids[0]
    as_cam, client = identity("camera", cam), identity("client", CLIENT)
    fusion_obs = _Heard(sessions["fusion"], observations_key(r, cam))
    fusion_status = _Heard(sessions["fusion"], camera_status_key(r, cam))
    client_pos = _Heard(sessions[client], position_key(r, "alpha"))
    camera_grant = _Heard(sessions[as_cam], clock_grant_key(r))
    sim_wait = _Heard(sessions["sim"], clock_wait_key(r, cam))
    answer = [(position_key(r, "alpha"), MARK + b"answer")]
    sessions["fusion"].declare_queryable(all_positions_key(r), lambda selector: answer)
    flows = {
        "camera_observations": (as_cam, observations_key(r, cam), fusion_obs),
        "camera_status": (as_cam, camera_status_key(r, cam), fusion_status),
        "fusion_positions": ("fusion", position_key(r, "alpha"), client_pos),
        "clock_grant": ("sim", clock_grant_key(r), camera_grant),
        "clock_wait": (as_cam, clock_wait_key(r, cam), sim_wait),
    }
    for label, (who, key, listener) in flows.items():
        if not sessions[who].wait_for_subscribers(key, MATCH_S):
            raise SpaceError(f"bench security: {who} heard of no subscriber of {key}")
        _until_routed(sessions[who], key, listener)
        for _ in range(attempts):
            sessions[who].publish(key, MARK + label.encode())
    deadline = time.monotonic() + MATCH_S  # the queryable's declaration reaches the router
    while not sessions[client].get(all_positions_key(r), 0.5) and time.monotonic() < deadline:
        pass
    queried = sum(len(sessions[client].get(all_positions_key(r), 1.0)) for _ in range(attempts))
    time.sleep(SETTLE_S)
    return {
        "camera_observations": {
            "sent": attempts, "at_fusion": fusion_obs(),
            "at_recorder": counter.count("camera_observations"),
        },
        "camera_status": {"sent": attempts, "at_fusion": fusion_status()},
        "fusion_positions": {"sent": attempts, "at_client": client_pos(),
                             "at_recorder": counter.count("fusion_positions")},
        "positions_query": {"sent": attempts, "answered": queried},
        "clock_grant": {"sent": attempts, "at_camera": camera_grant()},
        "clock_wait": {"sent": attempts, "at_sim": sim_wait()},
    }  # fmt: skip


# ----------------------------------------------------------------------------- latency


class _PerCamera:
    """Each camera's observations published from that camera's own session; subscriptions
    from one client session (what :func:`space.apps.bench.fusion_latency._publish_paced` needs)."""

    def __init__(self, room: RoomConfig, client: str) -> None:
        self.cameras = {c: _session(room, identity("camera", c)) for c in room.camera_ids}
        self.listener = _session(room, client)
        self.room = room

    def publish(self, key: str, payload: bytes) -> None:
        self.cameras[key.split("/")[3]].publish(key, payload)

    def close(self) -> None:
        for transport in [*self.cameras.values(), self.listener]:
            transport.close()


def run_latency_leg(room: RoomConfig, traffic: Sequence[tuple[str, Observation]],
                    truth_room: RoomConfig, priority: int = 0) -> dict[str, Any]:  # fmt: skip
    """The fusion node in its own process between the cameras' sessions and a client's, on
    ``room``'s router (a process too): latency and accuracy of what the client receives.
    Router, fusion node and this process's sessions run under ``SCHED_FIFO`` at ``priority``,
    as in ``space bench fusion`` (0: normal scheduling)."""
    secure = room.security.enabled
    fusion = dataclasses.replace(room.fusion, realtime_priority=priority)
    room = load_room(dump_room(dataclasses.replace(room, fusion=fusion), room.path))
    router = Router(room, priority)
    bus = _PerCamera(room, identity("client", CLIENT) if secure else "")
    got: list[tuple[bytes, int, int | None]] = []
    ready = threading.Event()
    bus.listener.subscribe(fusion_status_key(room.room), lambda k, p: ready.set())
    bus.listener.subscribe_timed(
        all_positions_key(room.room), lambda k, p, ns: got.append((p, time.perf_counter_ns(), ns))
    )
    credentials = ["--credentials", str(room.security.credentials)] if secure else []
    proc = _spawn(["-m", "space.nodes.fusion", "--config", str(room.path), "--log-level", "WARNING",
                   *credentials])  # fmt: skip
    sent: dict[int, tuple[int, int]] = {}
    try:
        if not ready.wait(60):
            raise SpaceError(f"bench security: the fusion node did not start: {proc.stderr.read()}")
        for key, _ in traffic[: 4 * len(room.camera_ids)]:
            bus.cameras[key.split("/")[3]].wait_for_subscribers(key, 5.0)
        _publish_paced(bus, traffic, code_period_ns(room), sent)
        time.sleep(0.3)
    finally:
        code = _end(proc)
        bus.close()
        router.stop()
    return _score_leg(got, sent, traffic, truth_room) | {"exit_code": code, "published": len(sent)}


def _score_leg(got, sent, traffic, truth_room: RoomConfig) -> dict[str, Any]:
    """Latency after the first ``WARMUP_S`` of traffic; the error of every position."""
    shift = next(iter(sent)) - traffic[0][1].timestamp_ns if sent else 0
    warm_ns = traffic[0][1].timestamp_ns + shift + round(WARMUP_S * 1e9)
    truth_at = robot_truth(truth_room, SYNTHETIC_START_S)
    published, received, errors, seen = [], [], [], set()
    for payload, t_ns, published_ns in got:
        pos = decode(payload, Position)
        stamp = pos.timestamp_ns
        if stamp in sent and stamp >= warm_ns and (stamp, pos.robot) not in seen:
            seen.add((stamp, pos.robot))
            sent_perf, sent_wall = sent[stamp]
            received.append((t_ns - sent_perf) / 1e9)
            if published_ns is not None:
                published.append((published_ns - sent_wall) / 1e9)
        truth = truth_at(stamp - shift).get(pos.robot)
        if truth is not None and pos.identity_bound and len(pos.cameras) >= 2:
            errors.append(float(np.linalg.norm(np.asarray(pos.position_m) - truth)))
    rms = float(np.sqrt(np.mean(np.square(errors)))) if errors else None
    return {
        **_percentiles_ms(published),
        "received": _percentiles_ms(received),
        "rmse_multi_m": rms,
        "positions_scored": len(errors),
    }


# ----------------------------------------------------------------------------- the bench


def run_security_bench(config: str | Path = EXAMPLE_ROOM, *, attempts: int = 20,
                       latency_s: float = 10.0, seed: int = 2024) -> dict[str, Any]:  # fmt: skip
    """Every part of the bench (see the module notes); ``latency_s`` 0 skips the latency."""
    base = load_room(config)
    with tempfile.TemporaryDirectory(prefix="space-bench-security-") as tmp:
        work = Path(tmp)
        synth = synthetic_room(base, work / "synthetic")
        room = _room(synth, work, f"tls/127.0.0.1:{free_port()}", secure=True)
        idents = room_identities(room)
        hosts = router_hosts(room)
        init_folder(room.security.credentials, room.room,
                    [(i, hosts if i == "router" else ()) for i in idents])  # fmt: skip
        router = Router(room)
        sessions: dict[str, Transport] = {}
        try:
            sessions = {i: _session(room, i) for i in idents if i != "router"}
            # Its own session: a session hears its own puts without the router.
            sessions["counter"] = _session(room, "recorder")
            counter = Tally(sessions["counter"], room.room)
            refused = run_sessions(room, work, counter, attempts)
            messages = run_messages(room, sessions, counter, attempts)
            legitimate = run_legitimate(room, sessions, counter, attempts)
        finally:
            for transport in sessions.values():
                transport.close()
            router_log = router.stop()
        latency = None
        if latency_s > 0:
            traffic = synthetic_observations(synth, camera_models(synth), latency_s, seed)
            plain = _room(synth, work, f"tcp/127.0.0.1:{free_port()}", secure=False)
            secure_room = _room(synth, work, f"tls/127.0.0.1:{free_port()}", secure=True)
            with realtime_priority(LATENCY_PRIORITY) as problem:
                priority = LATENCY_PRIORITY if problem is None else 0
                latency = {
                    "scheduling": current_scheduling()
                    + ("" if problem is None else f" ({problem})"),
                    "tcp": run_latency_leg(plain, traffic, synth, priority),
                    "tls": run_latency_leg(secure_room, traffic, synth, priority),
                }
    refusals = [line for line in router_log.splitlines() if "WARN" in line]
    return {
        "sessions_joined": sum(v["joined"] for v in refused.values()),
        "messages_delivered": sum(v["delivered"] for v in [*refused.values(), *messages.values()]),
        "legitimate_all_delivered": _all_delivered(legitimate),
        "sessions": refused,
        "messages": messages,
        "legitimate": legitimate,
        "latency": latency,
        "router": router.line,
        "router_refusals_logged": len(refusals),
        "router_refusal_example": _plain_log(refusals[0]) if refusals else None,
        "settings": {"attempts": attempts, "latency_s": latency_s, "seed": seed},
    }


def _all_delivered(legitimate: dict[str, dict[str, int]]) -> bool:
    return all(n == flow["sent"] for flow in legitimate.values() for k, n in flow.items()
               if k != "sent")  # fmt: skip


def _plain_log(line: str) -> str:
    """A log line without its terminal colours."""
    import re

    return re.sub(r"\x1b\[[0-9;]*m", "", line).strip()


# ----------------------------------------------------------------------------- output


def _ms(value: float | None) -> str:
    return "—" if value is None else f"{value:.2f}"


def format_security_bench(result: dict[str, Any]) -> str:
    """The bench as a table for people."""
    lines = ["sessions that must not join               attempts  joined  delivered"]
    for label, v in result["sessions"].items():
        lines.append(f"  {label:<40} {v['attempts']:>8} {v['joined']:>7} {v['delivered']:>10}")
    lines.append("messages that must not get through         attempts  delivered")
    for label, v in result["messages"].items():
        lines.append(f"  {label:<40} {v['attempts']:>8} {v['delivered']:>10}")
    lines.append("legitimate flows                           sent  arrived")
    for label, v in result["legitimate"].items():
        arrived = ", ".join(f"{k.replace('_', ' ')} {n}" for k, n in v.items() if k != "sent")
        lines.append(f"  {label:<40} {v['sent']:>4}  {arrived}")
    latency = result["latency"]
    if latency:
        lines.append("observation -> position over the fusion node   published p50/p99   "
                     "received p50/p99   RMS (>=2 cams)")  # fmt: skip
        for name in ("tcp", "tls"):
            leg = latency[name]
            rec = leg["received"]
            rms = "—" if leg["rmse_multi_m"] is None else f"{1e3 * leg['rmse_multi_m']:.2f} mm"
            lines.append(
                f"  {name:<44} {_ms(leg['p50_ms'])} / {_ms(leg['p99_ms'])} ms      "
                f"{_ms(rec['p50_ms'])} / {_ms(rec['p99_ms'])} ms      {rms}"
            )
        lines.append(f"  (router, fusion node and the bench's sessions: {latency['scheduling']})")
    lines.append(f"router: {result['router']}")
    lines.append(f"router log: {result['router_refusals_logged']} refused links, e.g. "
                 f"{result['router_refusal_example']}")  # fmt: skip
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``space bench security``."""
    parser.add_argument("--json", action="store_true", help="print the figures as one object")
    parser.add_argument("--attempts", type=int, default=20, help="tries of each attack")
    parser.add_argument("--latency-s", type=float, default=10.0,
                        help="seconds of the room's traffic per latency leg (0: none)")  # fmt: skip
    parser.add_argument("--config", type=Path, default=EXAMPLE_ROOM, help="the room")


def run(args: argparse.Namespace) -> int:
    """``space bench security``."""
    if args.attempts < 1:
        raise SpaceError(f"--attempts {args.attempts}: at least 1")
    result = run_security_bench(args.config, attempts=args.attempts, latency_s=args.latency_s)
    print(json.dumps(result) if args.json else format_security_bench(result))
    return 0
