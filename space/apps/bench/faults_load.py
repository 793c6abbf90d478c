"""The fault bench's scenarios on synthetic traffic: overload and a camera's clock off.

A room of its own: the router and the fusion node as real processes on loopback, and this
process publishing the four synthetic cameras' observations (``space.apps.bench.recorder``:
projected IREDs with noise, no images; 25 brackets a second per camera, the room's rate) at
the wall-clock pace of their capture times, restamped onto the current clock by a whole number
of identity code periods, as ``space replay --publish`` does; each scenario (and the
recorder's, once its process has started) goes on with the traffic from the current time,
however long what came before took, instead of skipping what it missed. No renderer competes
with the fusion node for the machine, so the figures are the fusion node's own.

- ``overload``: ``baseline_s`` at the room's rate, then ``overload_s`` at ``factor`` times it
  (the cameras' traffic is made at ``factor`` times the room's rate, of which the room's rate
  publishes every ``factor``-th frame and the overload every one: each a distinct, valid
  observation the node must check and fuse, as ``factor`` times the cameras or their frame
  rate would give), then ``after_s`` at the room's rate again. Figures: the positions'
  latency (wall clock on arrival here minus their capture time) at the room's rate and under
  overload, what the node dropped as ``overload`` (from its status), its longest input queue
  seen in the status, and its resident memory at the start and end of the overload.
- ``clock_offset``: ``baseline_s`` as the room runs, then one camera's clock ``offset_s``
  ahead (its capture times stamped that much later) for ``fault_s``, then right again. Figures:
  the node's offset estimate for that camera (the status's ``clock_offsets_s``) and when it
  named it, what it dropped as ``clock_offset``, the positions' error against the truth
  before, during and after, and the time after the clock is right again until that camera's
  observations are fused again.
- ``recorder_disk_full``: a recorder process writing onto a small tmpfs this bench mounts
  (``disk_mb``; needs root and ``mount``, else the scenario says why it was skipped); after
  ``baseline_s`` the tmpfs is filled to the last byte for ``fault_s`` (longer if the recorder
  has not yet had enough to write to find it full), then the filler is removed. Figures: how
  long until the recorder said so (its one line), how many such lines, how long after room came
  back until the file grew again, and the file read back after a clean stop: valid, the
  messages in it against those published, before, during and after.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from space.apps.bench.faults_base import (
    FaultBenchError,
    FaultRoom,
    ScenarioResult,
    rss_mb,
    wait_until,
)
from space.config import EXAMPLE_ROOM, RoomConfig, load_room
from space.messages import Position, encode

SYNTHETIC_START_S = 1000.0
ROOM_RATE_HZ = 25.0
LAG_S = 0.1
DISK_FULL_WAIT_S = 20.0  # longest the full disk lasts past fault_s, until the recorder says so


@dataclass(frozen=True)
class LoadOptions:
    """The synthetic scenarios' timings (s, wall time) and sizes."""

    baseline_s: float = 8.0
    overload_s: float = 30.0
    after_s: float = 5.0
    factor: int = 10
    fault_s: float = 8.0
    offset_s: float = 0.5
    offset_camera: str = "cam0"
    disk_mb: int = 16


class SyntheticRoom:
    """The router and fusion node of the synthetic room, and its traffic (see the notes)."""

    def __init__(self, workdir: Path, duration_s: float, factor: int = 1) -> None:
        from space.apps.bench.recorder import (
            SYNTHETIC_SPAN_NS,
            synthetic_traffic,
            write_synthetic_room,
        )
        from space.apps.replay import code_period_ns
        from space.fusion.step import camera_models

        workdir.mkdir(parents=True, exist_ok=True)
        room = write_synthetic_room(load_room(EXAMPLE_ROOM), workdir / "synthetic")
        self.fr = FaultRoom(room, workdir, cameras=room.camera_ids)
        self.room: RoomConfig = self.fr.room
        rate_hz = ROOM_RATE_HZ * factor
        span_ns = min(SYNTHETIC_SPAN_NS, round(0.5e9 / rate_hz))  # brackets never overlap
        traffic = synthetic_traffic(room, camera_models(room), duration_s=duration_s,
                                    rate_hz=rate_hz, start_s=SYNTHETIC_START_S,
                                    span_ns=span_ns)  # fmt: skip
        self.traffic = [(key, obs) for key, obs, _ in traffic]
        self.factor = factor
        self.period_ns = code_period_ns(self.room)
        self.shift_ns = 0
        self._next = 0
        self.published = 0
        self.skipped = 0

    def start(self) -> None:
        """Router, subscriber (positions and status only), fusion node; restamp from now."""
        from space.apps.replay import restamp_shift_ns

        self.fr.start_router()
        self.fr.listen(observations=False)
        self.fr.start_fusion()
        first = self.traffic[0][1].timestamp_ns
        self.shift_ns = restamp_shift_ns(first, time.time_ns() + 500_000_000, self.period_ns)
        self.resume()  # the first capture time must not lie in the past

    def resume(self) -> None:
        """Stamp the rest of the traffic later by whole code periods, so that its next
        observation is not in the past: a scenario starts from now, however long what came
        before it took (a process's start on a slow machine), instead of skipping the traffic
        it missed. Positions made before are then scored against the wrong truth: call it
        only between scenarios' phases that are scored apart."""
        if self._next >= len(self.traffic):
            return
        late_ns = time.time_ns() - (self.traffic[self._next][1].timestamp_ns + self.shift_ns)
        if late_ns > 0:
            self.shift_ns += -(-late_ns // self.period_ns) * self.period_ns

    def publish_for(
        self, duration_s: float, *, dense: bool = False, offset_ns: dict[str, int] | None = None
    ) -> float:
        """Publish the traffic at its capture times' pace for ``duration_s`` of capture time,
        at the room's rate (every ``factor``-th observation of a camera) or, ``dense``, all of
        it, a camera's stamps moved by ``offset_ns[camera]``; returns the monotonic time at the
        end. An observation whose capture time is already more than ``LAG_S`` past is skipped
        (counted in ``skipped``), never sent in a burst."""
        assert self.fr.transport is not None
        offset_ns = offset_ns or {}
        end_ns = None
        while self._next < len(self.traffic):
            key, obs = self.traffic[self._next]
            capture_ns = obs.timestamp_ns + self.shift_ns
            if end_ns is None:
                end_ns = capture_ns + round(duration_s * 1e9)
            if capture_ns >= end_ns:
                break
            self._next += 1
            if not dense and obs.sequence % self.factor:
                continue
            wait_s = (capture_ns - time.time_ns()) / 1e9
            if wait_s < -LAG_S:
                self.skipped += 1
                continue
            if wait_s > 0:
                time.sleep(wait_s)
            stamped = capture_ns + offset_ns.get(obs.camera, 0)
            self.fr.transport.publish(key, encode(dataclasses.replace(obs, timestamp_ns=stamped)))
            self.published += 1
        if end_ns is None:
            raise FaultBenchError("the synthetic traffic ran out")
        return time.monotonic()

    def error_m(self, pos: Position) -> float:
        return synthetic_error_m(self.room, self.shift_ns, pos)

    def errors_mm(self, start: float, end: float) -> tuple[float | None, float | None]:
        """(median, RMS) error (mm) of the positions heard in [start, end)."""
        errors = [self.error_m(p) for p in self.fr.heard.positions_between(start, end)]
        if not errors:
            return None, None
        rms = math.sqrt(sum(e * e for e in errors) / len(errors))
        return 1e3 * statistics.median(errors), 1e3 * rms

    def latencies_ms(self, start: float, end: float) -> list[float]:
        """Arrival here minus capture time (ms) of the positions heard in [start, end)."""
        to_wall_ns = time.time_ns() - time.monotonic_ns()
        with self.fr.heard.lock:
            return [(t * 1e9 + to_wall_ns - p.timestamp_ns) / 1e6
                    for t, p in self.fr.heard.positions if start <= t < end]  # fmt: skip

    def statuses(self, start: float, end: float) -> list[Any]:
        with self.fr.heard.lock:
            return [s for t, s in self.fr.heard.statuses if start <= t < end]

    def last_dropped(self) -> dict[str, int]:
        with self.fr.heard.lock:
            return dict(self.fr.heard.statuses[-1][1].dropped) if self.fr.heard.statuses else {}

    def settle_status(self) -> None:
        """Wait for two more status messages (what the node counted by now is in them)."""
        since = time.monotonic()
        wait_until(lambda: len(self.statuses(since, math.inf)) >= 2, 10.0)

    def close(self) -> dict[str, str]:
        return self.fr.close()


def synthetic_error_m(room: RoomConfig, shift_ns: int, pos: Position) -> float:
    """Distance (m) from a position of traffic restamped by ``shift_ns`` to its robot's (the
    nearest robot's, unbound) truth."""
    t_s = (pos.timestamp_ns - shift_ns) / 1e9 - SYNTHETIC_START_S
    robots = {r.id: r for r in room.robots}
    if pos.identity_bound and pos.robot in robots:
        return math.dist(pos.position_m, robots[pos.robot].position_m(t_s))
    return min(math.dist(pos.position_m, r.position_m(t_s)) for r in room.robots)


def percentiles(samples: list[float]) -> dict[str, float | int | None]:
    """n, p50, p99 and max of ``samples``."""
    if not samples:
        return {"n": 0, "p50": None, "p99": None, "max": None}
    ordered = sorted(samples)
    p99 = ordered[min(len(ordered) - 1, math.ceil(0.99 * len(ordered)) - 1)]
    return {"n": len(ordered), "p50": round(statistics.median(ordered), 2),
            "p99": round(p99, 2), "max": round(ordered[-1], 2)}  # fmt: skip


def _delta(after: dict[str, int], before: dict[str, int]) -> dict[str, int]:
    out = {k: v - before.get(k, 0) for k, v in after.items()}
    return {k: v for k, v in out.items() if v}


def overload(sr: SyntheticRoom, opts: LoadOptions) -> ScenarioResult:
    """See the module notes."""
    pid = sr.fr.children["fusion"].proc.pid
    start = time.monotonic()
    fault = sr.publish_for(opts.baseline_s)
    dropped_before = sr.last_dropped()
    rss_before = rss_mb(pid)
    sent_before = sr.published
    back = sr.publish_for(opts.overload_s, dense=True)
    rss_after = rss_mb(pid)
    sent = sr.published - sent_before
    # the first position after the overload whose wait is back within the room's figures
    end = sr.publish_for(opts.after_s)
    sr.settle_status()
    dropped = _delta(sr.last_dropped(), dropped_before)
    baseline = percentiles(sr.latencies_ms(start + 1.0, fault))
    during = percentiles(sr.latencies_ms(fault, back))
    after = percentiles(sr.latencies_ms(back, end))
    queued = max((s.queued for s in sr.statuses(fault, back + 2.0)), default=0)
    recovered = _first_position_within(sr, back, end, (baseline["p99"] or 0.0) + 5.0)
    p50_during, rms_during = sr.errors_mm(fault, back)
    p50_after, rms_after = sr.errors_mm(back, end)
    alive = sr.fr.survivors()
    return ScenarioResult(
        name="overload", survived=all(alive.values()),
        recover_s=None if recovered is None else round(recovered - back, 3),
        lost=dropped.get("overload", 0), sent=sent,
        error_during_mm=rms_during, error_after_mm=rms_after,
        error_during_p50_mm=p50_during, error_after_p50_mm=p50_after,
        details={
            "processes_alive": alive, "factor": opts.factor,
            "offered_per_s": round(sent / opts.overload_s, 1),
            "latency_ms_room_rate": baseline, "latency_ms_overload": during,
            "latency_ms_after": after, "fusion_dropped": dropped, "max_queued": queued,
            "rss_mb": [round(rss_before, 1), round(rss_after, 1)],
            "rss_growth_mb": round(rss_after - rss_before, 1),
        },
    )  # fmt: skip


def _first_position_within(
    sr: SyntheticRoom, start: float, end: float, bound_ms: float
) -> float | None:
    to_wall_ns = time.time_ns() - time.monotonic_ns()
    with sr.fr.heard.lock:
        for t, p in sr.fr.heard.positions:
            if start <= t < end and (t * 1e9 + to_wall_ns - p.timestamp_ns) / 1e6 <= bound_ms:
                return t
    return None


def clock_offset(sr: SyntheticRoom, opts: LoadOptions) -> ScenarioResult:
    """See the module notes."""
    camera = opts.offset_camera
    start = time.monotonic()
    fault = sr.publish_for(opts.baseline_s)
    dropped_before = sr.last_dropped()
    offset = {camera: round(opts.offset_s * 1e9)}
    back = sr.publish_for(opts.fault_s, offset_ns=offset)
    estimates = [(s.clock_offsets_s or {}).get(camera) for s in sr.statuses(fault, back)]
    named = [e for e in estimates if e is not None and abs(e) > 0.2]
    end = sr.publish_for(opts.after_s)
    sr.settle_status()
    dropped = _delta(sr.last_dropped(), dropped_before)
    recovered = sr.fr.heard.first_position_after(back, lambda p: camera in p.cameras)
    others = sorted({c for s in sr.statuses(back, end) for c in (s.clock_offsets_s or {})})
    last = sr.statuses(back, math.inf)
    final = dict(last[-1].clock_offsets_s or {}) if last else {}
    p50_base, _ = sr.errors_mm(start + 2.0, fault)
    p50_during, rms_during = sr.errors_mm(fault, back)
    p50_after, rms_after = sr.errors_mm(recovered or back, end)
    alive = sr.fr.survivors()
    fused_while_off = len([p for p in sr.fr.heard.positions_between(fault + 1.0, back)
                           if camera in p.cameras])  # fmt: skip
    return ScenarioResult(
        name="clock_offset", survived=all(alive.values()),
        recover_s=None if recovered is None else round(recovered - back, 3),
        lost=sum(dropped.values()), sent=sr.published,
        error_during_mm=rms_during, error_after_mm=rms_after,
        error_during_p50_mm=p50_during, error_after_p50_mm=p50_after,
        details={
            "processes_alive": alive, "camera": camera, "offset_s": opts.offset_s,
            "estimated_offset_s": round(statistics.median(named), 4) if named else None,
            "statuses_naming_it": f"{len(named)}/{len(estimates)}",
            "fusion_dropped": dropped, "error_before_p50_mm": p50_base,
            "positions_with_it_while_off": fused_while_off,
            "offsets_after_s": final, "cameras_estimated": others,
            "skipped_by_publisher": sr.skipped,
        },
    )  # fmt: skip


def recorder_disk_full(sr: SyntheticRoom, opts: LoadOptions) -> ScenarioResult:
    """See the module notes."""
    import contextlib
    import os
    import shutil
    import subprocess

    from space.viz import read_raw

    def skipped(reason: str) -> ScenarioResult:
        sr.publish_for(opts.baseline_s + opts.fault_s + opts.after_s)
        return ScenarioResult("recorder_disk_full", True, None, 0, 0, None, None, None, None,
                              {"skipped": reason})  # fmt: skip

    if os.geteuid() != 0 or shutil.which("mount") is None:
        return skipped("a small tmpfs needs root and mount")
    disk = sr.fr.workdir / "small-disk"
    disk.mkdir(exist_ok=True)
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={opts.disk_mb}m,mode=0700",
                           "tmpfs", str(disk)], capture_output=True, text=True)  # fmt: skip
    if done.returncode:
        return skipped(f"cannot mount a tmpfs: {done.stderr.strip()}")
    rrd = disk / "full.rrd"
    try:
        child = sr.fr.spawn("recorder", "space.nodes.recorder", "--rrd", str(rrd),
                            "--flush-s", "0.5", ready_text="recording room")  # fmt: skip
        if not child.ready.wait(120.0):
            raise FaultBenchError(f"the recorder did not start: {child.error_line()}")
        sr.resume()
        t0_ns, published = time.time_ns(), sr.published
        sr.publish_for(opts.baseline_s)
        fault_ns, fault = time.time_ns(), time.monotonic()
        filler = fill_file_system(disk)
        said = _when(lambda: any("cannot write" in line for line in list(child.lines)))
        # at least fault_s, and on until the recorder had something to write and said so
        while time.monotonic() - fault < opts.fault_s or (
            said.at is None and time.monotonic() - fault < opts.fault_s + DISK_FULL_WAIT_S
        ):
            sr.publish_for(0.5)
        size_full = rrd.stat().st_size
        filler.unlink()
        back_ns, back = time.time_ns(), time.monotonic()
        grew = _when(lambda: rrd.stat().st_size > size_full)
        sr.publish_for(opts.after_s)
        said_at, grown = said.result(10.0), grew.result(10.0)
        end_ns, published = time.time_ns(), sr.published - published
        child.stop()
        child.wait(60)
        lines = list(child.lines)
        alive = {**sr.fr.survivors(), "recorder": True}
        messages = read_raw(rrd)
        valid = True
    except Exception as exc:
        where = traceback.extract_tb(exc.__traceback__)[-1]
        error = f"{type(exc).__name__}: {exc} (at {Path(where.filename).name}:{where.lineno})"
        lines, messages, valid = [error], [], False
        alive, said_at, grown = sr.fr.survivors(), None, None
        t0_ns = fault_ns = back_ns = end_ns = published = 0
        back = fault = time.monotonic()
    finally:
        with contextlib.suppress(Exception):
            sr.fr.children["recorder"].stop()
        subprocess.run(["umount", "-l", str(disk)], check=False)
    phases = {"before": (t0_ns, fault_ns), "full": (fault_ns, back_ns), "after": (back_ns, end_ns)}
    kept = {k: sum(1 for m in messages if a <= m.received_ns < b) for k, (a, b) in phases.items()}
    observations = sum(1 for m in messages if m.key.endswith("/observations"))
    return ScenarioResult(
        name="recorder_disk_full", survived=all(alive.values()) and valid,
        recover_s=None if grown is None else round(grown - back, 3),
        lost=max(0, published - observations), sent=published,
        error_during_mm=None, error_after_mm=None,
        error_during_p50_mm=None, error_after_p50_mm=None,
        details={
            "processes_alive": alive, "disk_mb": opts.disk_mb, "file_valid": valid,
            "said_after_s": None if said_at is None else round(said_at - fault, 3),
            "lines_saying_so": sum(1 for line in lines if "cannot write" in line),
            "lines_writing_again": sum(1 for line in lines if "writing again" in line),
            "messages_kept": kept, "last_line": lines[-1] if lines else "",
        },
    )  # fmt: skip


class _When:
    """The monotonic time ``condition()`` first held, polled every 10 ms on a thread."""

    def __init__(self, condition) -> None:
        import threading

        self.at: float | None = None
        self._done = threading.Event()
        self._condition = condition
        threading.Thread(target=self._poll, daemon=True).start()

    def _poll(self) -> None:
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline:
            try:
                if self._condition():
                    self.at = time.monotonic()
                    break
            except OSError:
                pass
            time.sleep(0.01)
        self._done.set()

    def result(self, timeout_s: float) -> float | None:
        self._done.wait(timeout_s)
        return self.at


def _when(condition) -> _When:
    return _When(condition)


def fill_file_system(folder: Path) -> Path:
    """Fill ``folder``'s file system to the last byte; the filler file."""
    import contextlib
    import os

    filler = folder / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT, 0o600)
    try:
        for block in (1 << 20, 4096, 1):
            with contextlib.suppress(OSError):
                while True:
                    os.write(fd, b"\0" * block)
    finally:
        os.close(fd)
    return filler


LOAD_RUNNERS = {
    "overload": overload,
    "clock_offset": clock_offset,
    "recorder_disk_full": recorder_disk_full,
}


def run_load(
    names: tuple[str, ...], opts: LoadOptions, workdir: Path, progress=lambda _: None
) -> list[ScenarioResult]:
    """Start the synthetic room, run the chosen scenarios in turn, stop it."""
    duration_s = 5.0
    for name in names:
        duration_s += opts.baseline_s + opts.after_s
        duration_s += opts.overload_s if name == "overload" else opts.fault_s
        if name == "recorder_disk_full":
            duration_s += DISK_FULL_WAIT_S
    factor = opts.factor if "overload" in names else 1
    progress(f"synthetic traffic: {duration_s:.0f} s of four cameras at {ROOM_RATE_HZ:g} Hz"
             + (f" and {factor} times that" if factor > 1 else ""))  # fmt: skip
    sr = SyntheticRoom(workdir, duration_s, factor)
    results = []
    try:
        sr.start()
        if wait_until(lambda: sr.fr.heard.first_position_after(0.0), 1.0) is None:
            sr.publish_for(2.0)  # warm up: the first tracks
        for name in names:
            progress(f"scenario {name}")
            sr.resume()
            results.append(LOAD_RUNNERS[name](sr, opts))
    finally:
        last = sr.close()
    for result in results:
        result.details["last_lines"] = last
    return results
