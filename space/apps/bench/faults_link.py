"""The fault bench's ``link_degraded``: one camera host's link slowed, then cut, then back.

Two network namespaces this bench makes and removes, joined by a veth pair on 10.203.0.0/30 (an
address range that exists only inside them; nothing of the machine's own network is touched):
``room`` (10.203.0.1, loopback up) runs the router, the fusion node, a publisher of cameras
cam1-cam3's synthetic traffic and a listener that writes every position and fusion status it
hears to a file; ``cam`` (10.203.0.2) runs the publisher of cam0's traffic, a Zenoh client of
the router across the veth. Both publishers send the same synthetic traffic
(:mod:`space.apps.bench.faults_load`), restamped by the same shift onto the wall clock.

After ``baseline_s``, cam0's link is degraded for ``degraded_s``: a token bucket (``tc qdisc
tbf``) of ``rate_kbit`` with ``latency_ms`` of queue on its egress, so its observations wait in
the queue, arrive late and, past the queue, are dropped; then the link is cut (``ip link set
down``) for ``cut_s``, then restored. This kernel's ``tc`` may lack ``netem`` (delay with
jitter and random loss): then the token bucket is the degradation, and the figures say so.

Figures: the fusion node's drops by reason during the degraded link and the cut (``lost``;
``sent`` is what cam0 published meanwhile, at the room's rate: the rest never arrived, dropped
by the token bucket or by Zenoh's queue at the camera), the positions of the other cameras
going on meanwhile, whether the status named cam0 missing, and the time from the link restored
to the first position fused with cam0 again (the camera's socket first delivers what waited in
it, dropped as stale), waiting up to ``BACK_WAIT_S`` past ``after_s`` for it. Needs root,
``ip`` and ``tc``; the scenario says why it was skipped otherwise. ``python -m
space.apps.bench.faults_link publish|listen ...`` are the processes it runs in the namespaces.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from space.apps.bench.faults_base import FaultBenchError, ScenarioResult
from space.config import EXAMPLE_ROOM, ZenohSettings, dump_room, load_room
from space.messages import FusionStatus, MessageError, Position, decode, encode
from space.processes import Child

SUBNET = "10.203.0"
PORT = 7447
BACK_WAIT_S = 20.0


@dataclass(frozen=True)
class LinkOptions:
    """Timings (s, wall time) and the degraded link's token bucket."""

    baseline_s: float = 6.0
    degraded_s: float = 8.0
    cut_s: float = 5.0
    after_s: float = 8.0
    rate_kbit: int = 64
    latency_ms: int = 400
    camera: str = "cam0"


def _run(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run(list(argv), capture_output=True, text=True, timeout=30)


def _must(*argv: str) -> None:
    done = _run(*argv)
    if done.returncode:
        raise FaultBenchError(f"{' '.join(argv)}: {done.stderr.strip()}")


def why_not() -> str | None:
    """Why this machine cannot run the scenario, or None."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    missing = [c for c in ("ip", "tc") if shutil.which(c) is None]
    if missing:
        return f"{' and '.join(missing)} missing (apt-get install iproute2)"
    if f"{SUBNET}." in _run("ip", "-o", "addr").stdout:
        return f"{SUBNET}.0/30 is in use on this machine"
    return None


class Namespaces:
    """The ``room`` and ``cam`` namespaces and their veth pair (see the module notes)."""

    def __init__(self) -> None:
        tag = f"sp15-{os.getpid() % 100000}"
        self.room, self.cam = f"{tag}-room", f"{tag}-cam"
        self.made: list[str] = []

    def create(self) -> None:
        for ns in (self.room, self.cam):
            _must("ip", "netns", "add", ns)
            self.made.append(ns)
        _must("ip", "link", "add", "eth0", "netns", self.room, "type", "veth",
              "peer", "name", "eth0", "netns", self.cam)  # fmt: skip
        for ns, host in ((self.room, 1), (self.cam, 2)):
            _must("ip", "-n", ns, "addr", "add", f"{SUBNET}.{host}/30", "dev", "eth0")
            _must("ip", "-n", ns, "link", "set", "eth0", "up")
        _must("ip", "-n", self.room, "link", "set", "lo", "up")

    def exec_prefix(self, ns: str) -> list[str]:
        return ["ip", "netns", "exec", ns]

    def degrade(self, rate_kbit: int, latency_ms: int) -> str:
        """The camera's egress through a token bucket; what was applied."""
        netem = _run("ip", "netns", "exec", self.cam, "tc", "qdisc", "add", "dev", "eth0",
                     "root", "netem", "delay", "200ms", "50ms", "loss", "20%")  # fmt: skip
        if netem.returncode == 0:
            return "netem delay 200 ms ± 50 ms, loss 20 %"
        bucket = ["rate", f"{rate_kbit}kbit", "burst", "4kb", "latency", f"{latency_ms}ms"]
        _must("ip", "netns", "exec", self.cam, "tc", "qdisc", "add", "dev", "eth0", "root",
              "tbf", *bucket)  # fmt: skip
        reason = " ".join(netem.stderr.split())
        return f"tbf {rate_kbit} kbit/s, {latency_ms} ms queue (netem: {reason})"

    def restore(self) -> None:
        _must("ip", "netns", "exec", self.cam, "tc", "qdisc", "del", "dev", "eth0", "root")

    def cut(self, down: bool) -> None:
        _must("ip", "-n", self.cam, "link", "set", "eth0", "down" if down else "up")

    def remove(self) -> None:
        for ns in reversed(self.made):
            for pid in _run("ip", "netns", "pids", ns).stdout.split():
                with contextlib.suppress(ProcessLookupError, ValueError):
                    os.kill(int(pid), 9)
            _run("ip", "netns", "del", ns)
        self.made.clear()


def link_degraded(workdir: Path, opts: LinkOptions = LinkOptions()) -> ScenarioResult:
    """Run the scenario (see the module notes); a skipped result if the machine cannot."""
    reason = why_not()
    if reason is not None:
        return _skipped(reason)
    from space.apps.bench.faults_load import ROOM_RATE_HZ, SYNTHETIC_START_S, synthetic_error_m
    from space.apps.bench.recorder import write_synthetic_room
    from space.apps.replay import code_period_ns, restamp_shift_ns

    workdir.mkdir(parents=True, exist_ok=True)
    room = write_synthetic_room(load_room(EXAMPLE_ROOM), workdir / "synthetic")
    inside = f"tcp/127.0.0.1:{PORT}"
    across = f"tcp/{SUBNET}.1:{PORT}"
    client = ZenohSettings(mode="client", connect=(inside,), connect_timeout_s=10.0,
                           reconnect_initial_s=0.1, reconnect_max_s=0.25)  # fmt: skip
    room = dataclasses.replace(
        room, zenoh=client, router=ZenohSettings(mode="router", listen=(inside, across))
    )
    room_toml = dump_room(room, workdir / "room.toml")
    cam_toml = dump_room(
        dataclasses.replace(room, zenoh=dataclasses.replace(client, connect=(across,))),
        workdir / "cam.toml",
    )
    total_s = opts.baseline_s + opts.degraded_s + opts.cut_s + opts.after_s
    first_s = SYNTHETIC_START_S
    start_ns = time.time_ns() + 25_000_000_000  # publishers start at the same capture time
    shift_ns = restamp_shift_ns(round(first_s * 1e9), start_ns, code_period_ns(room))
    while round(first_s * 1e9) + shift_ns < start_ns:
        shift_ns += code_period_ns(room)
    ns = Namespaces()
    children: dict[str, Child] = {}
    heard = workdir / "heard.jsonl"
    try:
        ns.create()

        def spawn(name: str, where: str, *argv: str, ready: str = "\0") -> Child:
            cmd = [*ns.exec_prefix(where), sys.executable, "-m", *argv]
            child = children[name] = Child(name, cmd, workdir / f"{name}.log", ready)
            return child

        router = spawn("router", ns.room, "space.nodes.router", "--config", str(room_toml),
                       ready="router of room")  # fmt: skip
        if not router.ready.wait(60):
            raise FaultBenchError(f"the router did not start: {router.error_line()}")
        listener = spawn("listener", ns.room, __name__, "listen", "--config", str(room_toml),
                         "--out", str(heard), ready="ready")  # fmt: skip
        spawn("fusion", ns.room, "space.nodes.fusion", "--config", str(room_toml),
              "--log-level", "WARNING")  # fmt: skip
        common = ["--shift-ns", str(shift_ns), "--duration-s", str(total_s + BACK_WAIT_S + 2.0)]
        others = [c.id for c in room.cameras if c.id != opts.camera]
        spawn("publisher", ns.room, __name__, "publish", "--config", str(room_toml),
              "--cameras", ",".join(others), *common, ready="ready")  # fmt: skip
        spawn("camera", ns.cam, __name__, "publish", "--config", str(cam_toml),
              "--cameras", opts.camera, *common, ready="ready")  # fmt: skip
        if not listener.ready.wait(60):
            raise FaultBenchError(f"the listener did not start: {listener.error_line()}")
        wait_s = (start_ns - time.time_ns()) / 1e9
        if wait_s < 1.0:
            raise FaultBenchError("the publishers took too long to start on this machine")
        time.sleep(wait_s + opts.baseline_s)
        t_degraded = time.time_ns()
        applied = ns.degrade(opts.rate_kbit, opts.latency_ms)
        time.sleep(opts.degraded_s)
        t_cut = time.time_ns()
        ns.cut(True)
        time.sleep(opts.cut_s)
        ns.cut(False)
        ns.restore()
        t_back = time.time_ns()
        time.sleep(opts.after_s)
        deadline = time.monotonic() + BACK_WAIT_S  # on until the camera is back, or a while
        while not _back(heard, t_back, opts.camera) and time.monotonic() < deadline:
            time.sleep(0.5)
        t_end = time.time_ns()
        alive = {name: c.running() for name, c in children.items()}
        for name in ("publisher", "camera", "fusion", "listener", "router"):
            children[name].stop()
            children[name].wait(30)
        last = {name: c.error_line() for name, c in children.items()}
    finally:
        for child in children.values():
            child.stop(9)
        ns.remove()
    positions, statuses = _read_heard(heard)
    scored = load_room(room_toml)

    def errors_mm(a: int, b: int) -> tuple[float | None, float | None]:
        errors = [synthetic_error_m(scored, shift_ns, p) for t, p in positions if a <= t < b]
        if not errors:
            return None, None
        errors.sort()
        rms = (sum(e * e for e in errors) / len(errors)) ** 0.5
        return 1e3 * errors[len(errors) // 2], 1e3 * rms

    def dropped_at(t: int) -> dict[str, int]:
        before = [s for ts, s in statuses if ts <= t]
        return dict(before[-1].dropped) if before else {}

    def delta(a: int, b: int) -> dict[str, int]:
        after, before = dropped_at(b), dropped_at(a)
        out = {k: v - before.get(k, 0) for k, v in after.items()}
        return {k: v for k, v in out.items() if v}

    camera = opts.camera
    back_at = next((t for t, p in positions if t >= t_back and camera in p.cameras), None)
    with_it_cut = sum(1 for t, p in positions if t_cut <= t < t_back and camera in p.cameras)
    others_cut = sum(1 for t, p in positions if t_cut <= t < t_back and camera not in p.cameras)
    missing = any(camera in s.missing_cameras for t, s in statuses if t_cut <= t < t_back)
    p50_during, rms_during = errors_mm(t_degraded, t_back)
    p50_after, rms_after = errors_mm(back_at or t_back, t_end)
    return ScenarioResult(
        name="link_degraded", survived=all(alive.values()),
        recover_s=None if back_at is None else round((back_at - t_back) / 1e9, 3),
        lost=sum(delta(t_degraded, t_back + 2_000_000_000).values()),
        sent=round(ROOM_RATE_HZ * (t_back - t_degraded) / 1e9),
        error_during_mm=rms_during, error_after_mm=rms_after,
        error_during_p50_mm=p50_during, error_after_p50_mm=p50_after,
        details={
            "processes_alive": alive, "camera": camera, "degraded_by": applied,
            "dropped_degraded": delta(t_degraded, t_cut),
            "dropped_cut": delta(t_cut, t_back + 2_000_000_000),
            "positions_with_it_while_cut": with_it_cut,
            "positions_of_others_while_cut": others_cut,
            "named_missing_while_cut": missing, "last_lines": last,
            "phases_s": [round((t - start_ns) / 1e9, 2)
                         for t in (t_degraded, t_cut, t_back, t_end)],
        },
    )  # fmt: skip


def _back(heard: Path, since_ns: int, camera: str) -> bool:
    """Whether a position fused with ``camera`` was heard after ``since_ns``."""
    positions, _ = _read_heard(heard)
    return any(t >= since_ns and camera in p.cameras for t, p in positions)


def _skipped(reason: str) -> ScenarioResult:
    return ScenarioResult("link_degraded", True, None, 0, 0, None, None, None, None,
                          {"skipped": reason})  # fmt: skip


def _read_heard(path: Path) -> tuple[list[tuple[int, Position]], list[tuple[int, FusionStatus]]]:
    positions, statuses = [], []
    if not path.is_file():
        return positions, statuses
    for line in path.read_text(encoding="utf-8").splitlines():
        with contextlib.suppress(ValueError, MessageError):
            t_s, kind, payload = line.split(" ", 2)
            if kind == "p":
                positions.append((int(t_s), decode(payload.encode(), Position)))
            else:
                statuses.append((int(t_s), decode(payload.encode(), FusionStatus)))
    return positions, statuses


# ----------------------------------------------------------------------------- the processes


def _publish(args: argparse.Namespace) -> int:
    """Publish the chosen cameras' synthetic traffic, restamped by ``--shift-ns``."""
    from space.apps.bench.faults_load import ROOM_RATE_HZ, SYNTHETIC_START_S
    from space.apps.bench.recorder import synthetic_traffic
    from space.fusion.step import camera_models
    from space.runtime import stop_on_signals
    from space.transport import open_transport

    room = load_room(args.config)
    chosen = set(args.cameras.split(","))
    traffic = [(k, o) for k, o, _ in synthetic_traffic(
        room, camera_models(room), duration_s=args.duration_s, rate_hz=ROOM_RATE_HZ,
        start_s=SYNTHETIC_START_S) if o.camera in chosen]  # fmt: skip
    stop = threading.Event()
    with stop_on_signals(stop), open_transport(room.zenoh) as transport:
        print("ready", flush=True)
        for key, obs in traffic:
            stamp = obs.timestamp_ns + args.shift_ns
            if stop.wait(max(0.0, (stamp - time.time_ns()) / 1e9)):
                break
            if stamp < time.time_ns() - 100_000_000:
                continue  # never a burst of what is already late
            with contextlib.suppress(Exception):  # a link down: the put may fail
                transport.publish(key, encode(dataclasses.replace(obs, timestamp_ns=stamp)))
    return 0


def _listen(args: argparse.Namespace) -> int:
    """Write every position and fusion status heard, with the wall time, to ``--out``."""
    from space.messages import all_positions_key, fusion_status_key
    from space.runtime import stop_on_signals
    from space.transport import open_transport

    room = load_room(args.config)
    lock = threading.Lock()
    stop = threading.Event()
    with open(args.out, "w", encoding="utf-8") as out:

        def write(kind: str):
            def callback(key: str, payload: bytes) -> None:
                line = f"{time.time_ns()} {kind} {payload.decode('utf-8', 'replace')}\n"
                with lock:
                    out.write(line)

            return callback

        with stop_on_signals(stop), open_transport(room.zenoh) as transport:
            transport.subscribe(all_positions_key(room.room), write("p"))
            transport.subscribe(fusion_status_key(room.room), write("s"))
            print("ready", flush=True)
            while not stop.wait(0.5):
                with lock:
                    out.flush()
    return 0


def _main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m space.apps.bench.faults_link")
    sub = parser.add_subparsers(dest="what", required=True)
    pub = sub.add_parser("publish")
    pub.add_argument("--config", type=Path, required=True)
    pub.add_argument("--cameras", required=True)
    pub.add_argument("--shift-ns", type=int, required=True)
    pub.add_argument("--duration-s", type=float, required=True)
    listen = sub.add_parser("listen")
    listen.add_argument("--config", type=Path, required=True)
    listen.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    return _publish(args) if args.what == "publish" else _listen(args)


if __name__ == "__main__":
    sys.exit(_main())
