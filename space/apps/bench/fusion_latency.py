"""The fusion bench's latency: observations published in real time over Zenoh on loopback (a
router and clients) to the fusion node in its own process, timed to its positions, beside a
relay process that republishes each observation unchanged (the transport's floor) and the node
without its fusion step, which decodes and checks each observation and puts one position made
from it (the floor of a node that reads its messages: ``fusion_probe --floor``).
"""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from space.apps.bench.cpu_times import cpu_shares, cpu_times
from space.apps.replay import code_period_ns
from space.config import RoomConfig, ZenohSettings, dump_room
from space.errors import SpaceError
from space.messages import (
    Observation,
    Position,
    all_positions_key,
    bench_relay_key,
    decode,
    encode,
    fusion_status_key,
)
from space.processes import free_port
from space.realtime import current_scheduling, realtime_priority, use_realtime_priority

RELAY_HELLO = b"{}"
LATENCY_PRIORITY = 10  # SCHED_FIFO priority of the latency part's processes and sessions
MIN_TURN_S = 4.0  # the shortest turn of a leg (its first second is warm-up)


def relay_key(room: str) -> str:
    """Where the relay baseline republishes observations."""
    return bench_relay_key(room)


def relay_main(endpoint: str, room: str, priority: int = 0) -> None:
    """The baseline process: republish every observation of ``room`` unchanged, until
    SIGTERM; under ``SCHED_FIFO`` at ``priority`` as the fusion node is (0: normal)."""
    from space.messages import all_observations_key
    from space.runtime import stop_on_signals
    from space.transport import open_transport

    if priority > 0:
        use_realtime_priority(priority)
    stop = threading.Event()
    with (
        stop_on_signals(stop),
        open_transport(ZenohSettings(mode="client", connect=(endpoint,))) as transport,
    ):
        out = relay_key(room)
        transport.publish(out, RELAY_HELLO)  # declare the publisher before the first observation
        # On Zenoh's receiving thread, as the fusion node's queue is fed: the transport's floor.
        transport.subscribe(
            all_observations_key(room), lambda k, p: transport.publish(out, p), inline=True
        )
        print("ready", flush=True)
        stop.wait()


def _spawn(argv: list[str]) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip


def _end(proc: subprocess.Popen) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait(5)


def _percentiles_ms(samples_s: list[float]) -> dict[str, float | int | None]:
    if not samples_s:
        return {"p50_ms": None, "p99_ms": None, "max_ms": None, "samples": 0}
    values = 1e3 * np.asarray(samples_s)
    return {
        "p50_ms": float(np.percentile(values, 50)),
        "p99_ms": float(np.percentile(values, 99)),
        "max_ms": float(values.max()),
        "samples": int(values.size),
    }


def _publish_paced(
    transport,
    traffic: Sequence[tuple[str, Observation]],
    period_ns: int,
    sent: dict[int, tuple[int, int]],
    *,
    lead_s: float = 0.005,
) -> None:
    """Publish observations restamped onto the wall clock (shifted by whole identity code
    periods), each ``lead_s`` after its capture time; ``sent``: timestamp_ns -> send time
    (perf_counter_ns, time_ns)."""
    first = traffic[0][1].timestamp_ns
    shift = math.ceil((time.time_ns() - first) / period_ns) * period_ns
    for key, obs in traffic:
        stamped = dataclasses.replace(obs, timestamp_ns=obs.timestamp_ns + shift)
        payload = encode(stamped)
        wait_s = (stamped.timestamp_ns - time.time_ns()) / 1e9 + lead_s
        if wait_s > 0:
            time.sleep(wait_s)
        sent[stamped.timestamp_ns] = (time.perf_counter_ns(), time.time_ns())
        transport.publish(key, payload)


@dataclass(frozen=True)
class _Leg:
    """One latency measurement: the process to run, the key its output comes on and the type
    of that output, and where it says it is ready (None: a "ready" line on its stdout)."""

    argv: tuple[str, ...]
    output_key: str
    output_type: type
    status_key: str | None
    stages: Path | None = None  # where the process writes its stage times (fusion_probe)


def _measure_leg(
    bus,
    leg: _Leg,
    traffic: Sequence[tuple[str, Observation]],
    period_ns: int,
    warm_ns: int,
) -> _Turn:
    sent: dict[int, tuple[int, int]] = {}
    got: list[tuple[bytes, int, int | None]] = []
    statuses: list[bytes] = []
    ready = threading.Event()

    def on_status(key: str, payload: bytes) -> None:
        statuses.append(payload)
        ready.set()

    def on_output(key: str, payload: bytes, published_ns: int | None) -> None:
        got.append((payload, time.perf_counter_ns(), published_ns))

    if leg.stages is not None:
        leg.stages.unlink(missing_ok=True)  # a previous turn's
    handles = [bus.subscribe_timed(leg.output_key, on_output)]
    if leg.status_key is not None:
        handles.append(bus.subscribe(leg.status_key, on_status))
    proc = _spawn(list(leg.argv))
    try:
        if leg.status_key is None and proc.stdout.readline().strip() == "ready":
            time.sleep(0.3)  # let the relay's subscription reach the router
            ready.set()
        if not ready.wait(30):
            detail = proc.stderr.read() if proc.poll() is not None else "no answer"
            raise SpaceError(f"bench fusion: {' '.join(leg.argv)} did not start: {detail}")
        before = cpu_times()
        _publish_paced(bus, traffic, period_ns, sent)
        cpu = (before, cpu_times())
        time.sleep(0.2)
    finally:
        code = _end(proc)
        for handle in handles:
            handle.close()
    shift = next(iter(sent)) - traffic[0][1].timestamp_ns if sent else 0
    published, received, seen, unstamped = [], [], set(), 0
    firsts: dict[int, tuple[int, int]] = {}  # timestamp_ns -> (sent, first put) wall ns
    for payload, t, published_ns in got:
        if payload == RELAY_HELLO:
            continue
        timestamp_ns = decode(payload, leg.output_type).timestamp_ns
        if timestamp_ns in sent and timestamp_ns not in seen:
            seen.add(timestamp_ns)
            if timestamp_ns - shift >= warm_ns:
                sent_perf_ns, sent_wall_ns = sent[timestamp_ns]
                received.append((t - sent_perf_ns) / 1e9)
                if published_ns is None:
                    unstamped += 1
                else:
                    published.append((published_ns - sent_wall_ns) / 1e9)
                    firsts[timestamp_ns] = (sent_wall_ns, published_ns)
    return _Turn(
        published, received, unstamped, code, len(sent), firsts,
        dict(decode(statuses[-1]).dropped) if statuses else None,
        np.load(leg.stages) if leg.stages is not None and leg.stages.exists() else None,
        cpu,
    )  # fmt: skip


@dataclass
class _Turn:
    """One leg's run over one turn's traffic: its latencies (s), what it was sent, the first
    positions' (send, put) wall times by timestamp_ns, its drops, its probe's stages and the
    machine's CPU times before and after its traffic."""

    published: list[float]
    received: list[float]
    unstamped: int
    exit_code: int
    sent: int
    firsts: dict[int, tuple[int, int]]
    dropped: dict[str, int] | None
    stages: np.ndarray | None
    cpu: tuple[tuple[int, ...] | None, tuple[int, ...] | None] = (None, None)  # cpu_times


def turn_count(duration_s: float, turns: int) -> int:
    """How many turns each leg takes: ``turns``, fewer where a turn would be shorter than
    ``MIN_TURN_S``, at least one."""
    return max(1, min(turns, int(duration_s // MIN_TURN_S)))


def ratio(a: float | None, b: float | None) -> float | None:
    """``a / b``, or None where either is missing (or ``b`` is 0)."""
    return a / b if a is not None and b else None


def _pooled(turns: Sequence[_Turn]) -> dict[str, Any]:
    """One leg's figures over all its turns."""
    out: dict[str, Any] = {
        **_percentiles_ms([v for t in turns for v in t.published]),
        "received": _percentiles_ms([v for t in turns for v in t.received]),
        "unstamped": sum(t.unstamped for t in turns),
        "exit_code": next((t.exit_code for t in turns if t.exit_code != 0), 0),
        "published": sum(t.sent for t in turns),
        "cpu": cpu_shares([t.cpu for t in turns]),
    }
    drops = [t.dropped for t in turns if t.dropped is not None]
    if drops:
        total: dict[str, int] = {}
        for d in drops:
            for reason, count in d.items():
                total[reason] = total.get(reason, 0) + count
        out["dropped"] = total
    stages = [t.stages for t in turns if t.stages is not None and t.stages.size]
    if stages:
        firsts = {k: v for t in turns for k, v in t.firsts.items()}
        # the node's busy share over its own turns, not the relay's between them
        span_ns = sum(int(st[:, 5].max() - st[:, 1].min()) for st in stages)
        out["stages"] = decompose(np.concatenate(stages), firsts, span_ns)
    return out


# The parts of observation published -> position published, in order (see ``decompose``).
STAGE_PARTS = (
    ("transit", "Zenoh hop to the node's callback"),
    ("queued", "waiting for the node's previous observation"),
    ("handoff", "callback to fusing (queue hand-off, wake-up, GIL)"),
    ("decode", "decode and checks"),
    ("fuse", "fusion step to its first position"),
    ("publish", "first position encoded and put"),
)


def decompose(
    stages: np.ndarray, firsts: dict[int, tuple[int, int]], span_ns: int | None = None
) -> dict[str, Any]:
    """Split each observation's latency to its first position into ``STAGE_PARTS``.

    ``stages``: the fusion probe's rows (``space.apps.bench.fusion_probe.STAGES``);
    ``firsts``: timestamp_ns -> (wall ns the bench sent it, Zenoh timestamp of its first
    position). ``queued`` is the part of the time from the send to the fusing's start during
    which the node was still fusing the observation before it (one observation at a time):
    waiting in its input queue, or in the network while the receiving thread fused the one
    before; ``transit`` the rest of the time to the node's transport callback, ``handoff`` the
    rest to the fusing's start. Returns per part p50 and p99 (ms) and its mean over the
    observations in the total's top 1 % (where the tail comes from), the garbage collector's
    pauses inside callbacks and ``busy_share``, the share of the time the node spent fusing
    (what makes an observation wait for another) over ``span_ns`` (the time the node ran;
    None: from the first row's start to the last row's end)."""
    if stages.size == 0 or not firsts:
        return {"samples": 0}
    stages = stages[np.argsort(stages[:, 1])]
    previous_done = np.r_[0, stages[:-1, 5]]
    rows = [i for i, ts in enumerate(stages[:, 0]) if int(ts) in firsts]
    pairs = np.array([firsts[int(stages[i, 0])] for i in rows], dtype=np.int64)
    s = stages[rows]
    sent, put = pairs[:, 0], pairs[:, 1]
    start = np.maximum(s[:, 1], sent)
    heard = np.clip(s[:, 7], sent, start) if s.shape[1] > 7 else sent
    queued = np.clip(previous_done[rows] - sent, 0, None)
    queued = np.minimum(queued, start - sent)
    transit = np.clip(heard - sent - queued, 0, None)
    parts = {
        "transit": transit,
        "queued": queued,
        "handoff": start - sent - queued - transit,
        "decode": s[:, 2] - s[:, 1],
        "fuse": s[:, 3] - s[:, 2],
        "publish": put - s[:, 3],
    }
    total = put - sent
    tail = total >= np.percentile(total, 99)
    if span_ns is None:
        span_ns = int(stages[-1, 5] - stages[0, 1])
    span_ns = max(span_ns, 1)
    busy = float(np.sum(stages[:, 5] - stages[:, 1])) / span_ns
    out: dict[str, Any] = {"samples": len(rows), "busy_share": busy}
    for name, values in {**parts, "total": total}.items():
        ms = values / 1e6
        out[name] = {
            "p50_ms": float(np.percentile(ms, 50)),
            "p99_ms": float(np.percentile(ms, 99)),
            "tail_mean_ms": float(ms[tail].mean()),
        }
    gc_ms = s[:, 6] / 1e6
    out["gc"] = {"pauses": int(np.count_nonzero(gc_ms)), "max_ms": float(gc_ms.max()),
                 "tail_mean_ms": float(gc_ms[tail].mean())}  # fmt: skip
    return out


def run_latency(
    room: RoomConfig,
    workdir: Path,
    traffic: Sequence[tuple[str, Observation]],
    *,
    duration_s: float,
    warmup_s: float = 1.0,
    priority: int = LATENCY_PRIORITY,
    turns: int = 1,
) -> dict[str, Any]:
    """End-to-end latency over Zenoh on loopback with the fusion node in its own process, and
    the relay baseline and the node's floor (the node without its fusion step) the same way;
    ``traffic`` of the synthetic room, ``duration_s`` of it.

    ``turns``: the three legs take turns, each on ``duration_s / turns`` of the traffic (the
    first ``warmup_s`` of every turn unscored; each turn at least ``MIN_TURN_S``, so fewer
    turns if need be), node, relay, floor and then the other way round: where the machine's
    speed moves within minutes, the legs then see the same spells of it. The figures are over
    every turn's samples together, and each turn's ratio of p99s to the relay's is given too.

    Both processes, and this one's Zenoh sessions (the router, the publisher of observations
    and the subscriber), run under ``SCHED_FIFO`` at ``priority`` as a deployment would run
    its latency-critical nodes (0, or where that is not permitted: normal scheduling; the
    result says which). This thread, which publishes, keeps it too while the legs run: at
    normal priority it could be preempted holding the interpreter's lock, which the
    subscriber's callbacks wait for."""
    from space.transport import open_transport

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    client = ZenohSettings(mode="client", connect=(endpoint,), connect_timeout_s=10.0)
    with realtime_priority(priority) as problem:
        scheduling = current_scheduling() + ("" if problem is None else f" ({problem})")
        priority = priority if problem is None else 0
        fusion = dataclasses.replace(room.fusion, realtime_priority=priority)
        config = dump_room(
            dataclasses.replace(room, zenoh=client, fusion=fusion), workdir / "latency-room.toml"
        )
        turns = turn_count(duration_s, turns)
        turn_s = duration_s / turns
        first = traffic[0][1].timestamp_ns
        chosen = [(k, o) for k, o in traffic if o.timestamp_ns - first <= turn_s * 1e9]
        warm_ns = first + round(warmup_s * 1e9)

        def probe(stages: Path, *mode: str) -> _Leg:
            """The fusion node under the probe's stopwatch (``--floor``: without its step)."""
            argv = ("-m", "space.apps.bench.fusion_probe", *mode, str(stages), "--config",
                    str(config), "--log-level", "WARNING")  # fmt: skip
            return _Leg(argv, all_positions_key(room.room), Position,
                        fusion_status_key(room.room), stages)  # fmt: skip

        legs = {
            "node": probe(workdir / "node-stages.npy"),
            "relay": _Leg(
                ("-m", "space.apps.bench.fusion", "--relay", endpoint, room.room, str(priority)),
                relay_key(room.room),
                Observation,
                None,
            ),
            "floor": probe(workdir / "floor-stages.npy", "--floor"),
        }
        out: dict[str, Any] = {
            "endpoint": "loopback tcp, router + clients, no multicast scouting",
            "scheduling": scheduling,
        }
        with (
            open_transport(ZenohSettings(mode="router", listen=(endpoint,))),
            open_transport(ZenohSettings(mode="client", connect=(endpoint,))) as bus,
        ):
            runs: dict[str, list[_Turn]] = {name: [] for name in legs}
            order = ("node", "relay", "floor")
            for turn in range(turns):
                for name in order if turn % 2 == 0 else order[::-1]:
                    runs[name].append(
                        _measure_leg(bus, legs[name], chosen, code_period_ns(room), warm_ns)
                    )
        for name, leg_runs in runs.items():
            out[name] = _pooled(leg_runs)
        out["p99_ratio"] = ratio(out["node"]["p99_ms"], out["relay"]["p99_ms"])
        out["floor_p99_ratio"] = ratio(out["floor"]["p99_ms"], out["relay"]["p99_ms"])
        out["turns"] = turns
        out["turn_p99_ratios"] = [
            ratio(_percentiles_ms(n.published)["p99_ms"], _percentiles_ms(r.published)["p99_ms"])
            for n, r in zip(runs["node"], runs["relay"], strict=True)
        ]
        out["turn_steal"] = [
            [None if (c := cpu_shares([t.cpu])) is None else c["steal"] for t in runs[name]]
            for name in ("node", "relay")
        ]
        out["floor_turn_p99_ratios"] = [
            ratio(_percentiles_ms(f.published)["p99_ms"], _percentiles_ms(r.published)["p99_ms"])
            for f, r in zip(runs["floor"], runs["relay"], strict=True)
        ]
    return out
