"""The fusion bench's capture -> position received for rendered traffic, over Zenoh.

The rendered chain (:mod:`space.apps.bench.fusion_rendered`) gives every camera's messages
with the time its frame was read out (the simulated clock) and the camera step's measured
time on it. Here each pipeline's messages are published in real time, each at its frame's
readout end plus the camera step's time (one message at a time per camera: a step that is
still busy with the previous frame delays the next message), restamped onto the wall clock
by whole identity-code periods; a real fusion node (``space fusion`` in its own process,
under :mod:`~space.apps.bench.fusion_probe`'s stopwatch) fuses them and a subscriber here
takes its positions. Capture -> position received is the arrival here minus the capture time
the position carries (its newest frame's mid-exposure).

Each position's latency is split into parts that add up to it (:data:`PARTS`): the sensor
(mid-exposure to the end of the frame's readout: physics), the camera step, waiting for the
camera's previous step, the publisher being late, the hop to the fusion node and its work up
to the position's put (the Zenoh timestamp of the position), and the hop to the subscriber.
Each part's p50, p99 and its mean over the positions in the total's top 1 % say where the tail
comes from. A position carries the newest frame its track applied, so a position answering
one camera's message may carry another camera's frame published a little earlier: its node
part then runs from that message's publication. A position whose capture time is that of no
message published is counted, not split.

The camera step's time is its CPU time (``time.process_time_ns`` in the rendering process:
what the step costs on a core of its own) unless ``step_time="wall"`` (its wall time as
measured while rendering, which on a machine shared with other work holds their time too).
"""

from __future__ import annotations

import dataclasses
import gc
import math
import threading
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from space.apps.bench.fusion_latency import (
    LATENCY_PRIORITY,
    _end,
    _percentiles_ms,
    _spawn,
    decompose,
)
from space.apps.replay import code_period_ns
from space.config import RoomConfig, ZenohSettings, dump_room
from space.errors import SpaceError
from space.messages import (
    Observation,
    Position,
    all_positions_key,
    decode,
    encode,
    fusion_status_key,
    observations_key,
)
from space.processes import free_port
from space.realtime import current_scheduling, realtime_priority

# The parts of capture -> position received, in order (they add up to it).
PARTS = (
    ("sensor", "sensor: mid-exposure -> frame read out"),
    ("camera_step", "camera step on the frame"),
    ("camera_queue", "waiting for the camera's previous step"),
    ("publisher_late", "publisher late (this process)"),
    ("node", "hop to the fusion node, its work, the put"),
    ("delivery", "hop from the node to the subscriber"),
)
START_LEAD_S = 0.5  # the first message is published this long after the publishing starts


@dataclass(frozen=True)
class Scheduled:
    """One camera message as its node publishes it: ``capture_ns`` its capture time (the
    message's timestamp), ``ready_ns`` when its last frame was read out, ``step_ns`` the
    camera step's time on it, ``due_ns`` when the node publishes it (all the simulated
    clock's ns but ``step_ns``, a duration)."""

    key: str
    obs: Observation
    ready_ns: int
    step_ns: int
    due_ns: int

    @property
    def capture_ns(self) -> int:
        return self.obs.timestamp_ns


def schedule(per_camera: Iterable[Sequence[Any]], room_id: str, *, step_time: str = "cpu"):
    """Every camera's messages (``fusion_rendered.Timed``, in the order the camera made them)
    as its node publishes them: at the readout of the message's last frame plus the step's
    time (``step_time`` "cpu" or "wall"), after the camera's previous message; sorted by
    ``due_ns``."""
    if step_time not in ("cpu", "wall"):
        raise SpaceError(f"bench fusion: step time must be cpu or wall, got {step_time!r}")
    out = []
    for timed in per_camera:
        busy = 0
        for t in timed:
            took = t.cpu_ns if step_time == "cpu" else t.compute_ns
            busy = max(busy, t.ready_ns) + took
            key = observations_key(room_id, t.frame.obs.camera)
            out.append(Scheduled(key, t.frame.obs, t.ready_ns, took, busy))
    return sorted(out, key=lambda s: s.due_ns)


def _restamped(obs: Observation, shift_ns: int) -> Observation:
    moved = {"timestamp_ns": obs.timestamp_ns + shift_ns}
    if obs.span_start_ns is not None:
        moved["span_start_ns"] = obs.span_start_ns + shift_ns
    return dataclasses.replace(obs, **moved)


def split(
    scheduled: Sequence[Scheduled],
    sent_ns: Sequence[int],
    shift_ns: int,
    positions: Iterable[tuple[Position, int, int | None]],
    warm_ns: int,
) -> dict[str, Any]:
    """Capture -> position received and its :data:`PARTS` from what was published
    (``scheduled``, each sent at wall ``sent_ns``, its times moved by ``shift_ns`` onto the
    wall clock) and what came back: (position, wall ns received, Zenoh timestamp of its put
    or None). Positions whose capture (simulated clock) is before ``warm_ns`` are left out."""
    by_capture = {
        s.capture_ns + shift_ns: (s, sent) for s, sent in zip(scheduled, sent_ns, strict=True)
    }
    received, put_latency, rows, unsplit = [], [], [], 0
    for pos, received_ns, put_ns in positions:
        if pos.timestamp_ns - shift_ns < warm_ns:
            continue
        received.append((received_ns - pos.timestamp_ns) * 1e-9)
        if put_ns is not None:
            put_latency.append((put_ns - pos.timestamp_ns) * 1e-9)
        source = by_capture.get(pos.timestamp_ns)
        if source is None or put_ns is None:
            unsplit += 1
            continue
        s, sent = source
        due = s.due_ns + shift_ns
        rows.append(
            (
                s.ready_ns - s.capture_ns,
                s.step_ns,
                s.due_ns - s.ready_ns - s.step_ns,
                sent - due,
                put_ns - sent,
                received_ns - put_ns,
            )
        )
    out: dict[str, Any] = {
        "received": _percentiles_ms(received),
        "published": _percentiles_ms(put_latency),
        "positions": len(received),
        "unsplit": unsplit,
        "parts": {},
    }
    if rows:
        parts = np.asarray(rows, dtype=np.float64) * 1e-6
        total = parts.sum(axis=1)
        tail = total >= np.percentile(total, 99)
        for (name, _), values in zip(PARTS, parts.T, strict=True):
            out["parts"][name] = {
                "p50_ms": float(np.percentile(values, 50)),
                "p99_ms": float(np.percentile(values, 99)),
                "tail_mean_ms": float(values[tail].mean()),
            }
        out["parts"]["total"] = {
            "p50_ms": float(np.percentile(total, 50)),
            "p99_ms": float(np.percentile(total, 99)),
            "tail_mean_ms": float(total[tail].mean()),
        }
    return out


def _measure(
    bus,
    argv: Sequence[str],
    room: RoomConfig,
    scheduled: Sequence[Scheduled],
    warm_ns: int,
    stages: Path,
) -> dict[str, Any]:
    """One pipeline's messages through a fresh fusion node (``argv``) to this subscriber."""
    got: list[tuple[bytes, int, int | None]] = []
    ready = threading.Event()

    def on_position(key: str, payload: bytes, put_ns: int | None) -> None:
        got.append((payload, time.time_ns(), put_ns))

    handles = [
        bus.subscribe_timed(all_positions_key(room.room), on_position),
        bus.subscribe(fusion_status_key(room.room), lambda k, p: ready.set()),
    ]
    stages.unlink(missing_ok=True)
    proc = _spawn(list(argv))
    period_ns = code_period_ns(room)
    sent: list[int] = []
    # This process stands in for the camera nodes (small processes) and holds every rendered
    # message: a collection of its heap would hold up publishing and the subscriber for tens
    # of milliseconds, which no camera node does. Collected once here, then off for the leg.
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        if not ready.wait(30):
            detail = proc.stderr.read() if proc.poll() is not None else "no answer"
            raise SpaceError(f"bench fusion: the fusion node did not start: {detail}")
        first_due = scheduled[0].due_ns
        start = time.time_ns() + round(START_LEAD_S * 1e9)
        shift = math.ceil((start - first_due) / period_ns) * period_ns
        moved = [_restamped(s.obs, shift) for s in scheduled]
        for s, obs in zip(scheduled, moved, strict=True):
            wait_s = (s.due_ns + shift - time.time_ns()) * 1e-9
            if wait_s > 0:
                time.sleep(wait_s)
            sent.append(time.time_ns())
            bus.publish(s.key, encode(obs))
        time.sleep(0.3)
    finally:
        gc.enable()
        gc.unfreeze()
        code = _end(proc)
        for handle in handles:
            handle.close()
    positions = [(decode(p, Position), t, put) for p, t, put in got]
    out = split(scheduled, sent, shift, positions, warm_ns)
    out["published_messages"] = len(sent)
    out["exit_code"] = code
    if stages.exists():
        firsts: dict[int, tuple[int, int]] = {}
        by_capture = {s.capture_ns + shift: t for s, t in zip(scheduled, sent, strict=True)}
        for pos, _, put in positions:
            if put is not None and pos.timestamp_ns in by_capture:
                firsts.setdefault(pos.timestamp_ns, (by_capture[pos.timestamp_ns], put))
        out["node_stages"] = decompose(np.load(stages), firsts)
    return out


def run_received(
    room: RoomConfig,
    workdir: Path,
    pipelines: Mapping[str, Iterable[Sequence[Any]]],
    *,
    duration_s: float,
    warmup_s: float = 1.0,
    step_time: str = "cpu",
    priority: int = LATENCY_PRIORITY,
) -> dict[str, Any]:
    """Capture -> position received of each pipeline's rendered messages (name -> per camera
    a sequence of ``fusion_rendered.Timed``), the first ``duration_s`` of them, each through
    its own fusion node process over Zenoh on loopback (a router, clients); the node, the
    router and this process's sessions under ``SCHED_FIFO`` at ``priority`` where permitted
    (as in ``fusion_latency.run_latency``; the result says which)."""
    from space.transport import open_transport

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    client = ZenohSettings(mode="client", connect=(endpoint,), connect_timeout_s=10.0)
    out: dict[str, Any] = {
        "endpoint": "loopback tcp, router + clients, no multicast scouting",
        "step_time": step_time,
    }
    with realtime_priority(priority) as problem:
        out["scheduling"] = current_scheduling() + ("" if problem is None else f" ({problem})")
        priority = priority if problem is None else 0
        fusion = dataclasses.replace(room.fusion, realtime_priority=priority)
        config = dump_room(
            dataclasses.replace(room, zenoh=client, fusion=fusion), workdir / "received-room.toml"
        )
        stages = workdir / "received-stages.npy"
        argv = ("-m", "space.apps.bench.fusion_probe", str(stages), "--config", str(config),
                "--log-level", "WARNING")  # fmt: skip
        with (
            open_transport(ZenohSettings(mode="router", listen=(endpoint,))),
            open_transport(client) as bus,
        ):
            for name, per_camera in pipelines.items():
                scheduled = schedule(per_camera, room.room, step_time=step_time)
                if not scheduled:
                    continue
                first = min(s.capture_ns for s in scheduled)
                end_ns = first + round(duration_s * 1e9)
                chosen = [s for s in scheduled if s.capture_ns <= end_ns]
                warm_ns = first + round(warmup_s * 1e9)
                out[name] = _measure(bus, argv, room, chosen, warm_ns, stages)
    return out
