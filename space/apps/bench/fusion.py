"""``space bench fusion``: the fusion node in the simulated example room, against ground truth.

The room of ``deploy/room.example.toml`` (four corner cameras, three robots; alpha and bravo
cross twice per 20 s lap with their IREDs about 5 cm apart) is run two ways:

- **rendered** (the headline figures): simulated frames of the room's cameras (the physical
  simulator, every camera on its own clock phase, identity codes blinking) -> the camera step
  with the calibration files :func:`space.calibration.room.calibrate_room_sim` produced from other
  simulated sessions -> observations -> the fusion node's step; every camera for ``real_s``
  (60 s by default), then each alone in turn for ``real_single_s`` in all.
- **synthetic**: ``space.fusion.synthetic`` observations (projected IREDs with 0.1 px and 1 %
  range noise, identity codes blinking, unsynchronised cameras at 25 brackets/s) for
  ``duration_s`` with every camera, then ``single_s`` with one camera at a time; the fusion
  knows exactly the cameras the traffic is made with. It isolates the fusion from the camera
  chain, and its traffic feeds the throughput and latency parts.

Figures, each beside its baseline from the same run:

- ``rmse_multi_m``: 3D RMS error of the published (bound) positions fused from two or more
  cameras, as each position names them (the cameras whose resolved spots updated its track
  within the tracker's ``camera_window_s``; a position resting on predictions and blended
  spots names none and counts only among every bound position);
  ``rmse_multi_dlt_m``: linear (DLT) triangulation of the same observations: each
  bracket's spot of a robot with, from every other camera, that robot's spot nearest in time
  (within ``dlt_window_s``; the truth says which spot is whose, a favour to the baseline),
  scored at the bracket's time; ``rmse_multi_dlt_interpolated_m`` and ``rmse_multi_snapshot_m``:
  DLT and the point solver (pixels only: the weighted, robust triangulation) with every other
  camera's spot interpolated to the bracket's time
  from that camera's spots before and after it (stronger baselines than the observations as
  they are, since the cameras are not synchronised);
- ``max_multi_m``: the largest error of those positions (a coasting spike shows here);
- ``rel_err_single_pct``: RMS of error / camera distance of the positions fused from one
  camera;
- ``seen_share``: per robot, the share of the brackets whose camera has its IRED in the image
  in which that camera saw its spot, alone or blended with a neighbour's (an IRED dark for its
  code's 0 bits is not seen then; current-level codes keep every IRED lit);
- ``identity_swaps``: times a bound name went to a position that is clearly another robot's;
- ``observations_per_s``: camera observations (one camera's spot of one IRED) per CPU second
  through the tracker's association and update, pinned to one core; beside it the whole node
  path (decode, fuse, name, encode) and JSON decode+encode alone;
- ``latency_p50_ms``/``latency_p99_ms``: over Zenoh on loopback (a router; the fusion node as a
  separate client process; this process a client publishing observations in real time and
  subscribing to positions): observation published -> position published, the latter the
  Zenoh timestamp the node's session gives the position's sample as it puts it (the same
  machine's clock as the observation's send time); ``latency_received_p50_ms``/``_p99_ms``:
  to the position's arrival at this process, one hop through the router further. Beside both
  a relay process that republishes each observation unchanged (the transport's floor), and
  the node's floor: the same node with its fusion step left out, which receives, decodes and
  checks every observation and puts one position made from it (``latency.floor``,
  ``latency.floor_p99_ratio``: what a node that reads its messages costs before any fusion).
  The legs take turns (``--latency-turns``, 4 by default: node, relay, floor, then the other
  way round), so all see the same spells of a machine whose speed moves; the figures are over
  every turn's samples, ``latency.turn_p99_ratios`` each turn's ratio of p99s.
- ``latency_capture_received``: per pipeline of the rendered chain (per-frame and bracket, the
  same frames), capture -> position received p50/p99: the rendered messages published in real
  time over Zenoh, each at its frame's readout end plus the camera step's time, to a fusion
  node process and a subscriber here; the parts it is made of (sensor, camera step, waiting,
  hops, the node) beside it (``fusion_received``; ``--received-s``, ``--step-time``).

Rooms: ``--config`` takes a room TOML or a shipped room by name (``fusion_synthetic.ROOMS``):
``example`` (the default, above) and ``hall`` (``space/rooms/hall.toml``: 20 x 15 x 4 m, 16
cameras on the walls and the ceiling, 12 robots; synthetic observations only, ``--real-s 0``).
The latency part's node runs under ``fusion_probe``'s stopwatch, and the bench splits its
latency into the Zenoh hop to the node's callback, waiting for the node's previous
observation, the hand-off to its fusing thread, decode, the fusion step and the first put
(``fusion_latency.decompose``).

Each part is a module of its own: ``fusion_scoring`` (the scorer and its baselines),
``fusion_synthetic``, ``fusion_rendered``, ``fusion_throughput`` and ``fusion_latency`` (with
the relay, which ``--relay`` runs); this one runs them and reports the figures.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

from space.apps.bench.fusion_latency import STAGE_PARTS, relay_main, run_latency
from space.apps.bench.fusion_received import PARTS
from space.apps.bench.fusion_rendered import (
    PIPELINES,
    calibrated_room,
    run_real_chain,
    score_rendered,
)
from space.apps.bench.fusion_scoring import Frame, Scorer, robot_truth, single_windows
from space.apps.bench.fusion_synthetic import (
    SYNTHETIC_START_S,
    room_path,
    run_synthetic,
    synthetic_observations,
    synthetic_room,
)
from space.apps.bench.fusion_throughput import run_throughput
from space.config import EXAMPLE_ROOM, load_room

__all__ = [
    "EXAMPLE_ROOM",
    "SYNTHETIC_START_S",
    "TARGETS",
    "Frame",
    "Scorer",
    "add_arguments",
    "calibrated_room",
    "format_fusion_bench",
    "robot_truth",
    "run",
    "run_fusion_bench",
    "run_real_chain",
    "score_rendered",
    "single_windows",
    "synthetic_observations",
    "synthetic_room",
]

TARGETS = {
    "rmse_multi_m": 0.005,
    "rel_err_single_pct": 1.5,
    "identity_swaps": 0,
    "observations_per_s": 20_000,
    "latency_p99_ms": 2.0,
}


def run_fusion_bench(
    config: str | Path = EXAMPLE_ROOM,
    *,
    duration_s: float = 60.0,
    single_s: float = 20.0,
    latency_s: float = 20.0,
    real_s: float = 60.0,
    real_single_s: float = 20.0,
    workers: int = 2,
    seed: int = 2024,
    repeats: int = 3,
    workdir: str | Path | None = None,
    received_s: float = 20.0,
    step_time: str = "cpu",
    latency_turns: int = 4,
) -> dict[str, Any]:
    """Run every part of the bench (see the module notes); ``real_s`` 0 skips the real chain,
    ``latency_s`` 0 the Zenoh part (in ``latency_turns`` turns of each leg), ``received_s`` 0
    the rendered chain's over Zenoh;
    ``step_time``: the camera step's time the rendered messages are published after (cpu,
    wall). ``workdir`` keeps the calibration and configurations (and reuses a calibration
    already there). Returns the figures as a JSON-ready dict."""
    room = load_room(config)
    with tempfile.TemporaryDirectory(prefix="space-bench-fusion-") as tmp:
        work = Path(workdir) if workdir is not None else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        synthetic, synth_room, traffic = run_synthetic(
            room, work, duration_s=duration_s, single_s=single_s, seed=seed
        )
        first = traffic[0][1].timestamp_ns
        all_cameras = [t for t in traffic if t[1].timestamp_ns - first <= duration_s * 1e9]
        throughput = run_throughput(synth_room, all_cameras[: 25 * 4 * 20], repeats=repeats)
        latency = (
            run_latency(synth_room, work, all_cameras, duration_s=latency_s, turns=latency_turns)
            if latency_s > 0
            else None
        )
        real = (
            run_real_chain(
                room,
                work,
                real_s=real_s,
                single_s=real_single_s,
                workers=workers,
                received_s=received_s,
                step_time=step_time,
            )
            if real_s > 0
            else None
        )
    node = (latency or {}).get("node", {})
    headline = real if real is not None else synthetic
    return {
        "room": room.room,
        "cameras": len(room.cameras),
        "robots": len(room.robots),
        "rmse_multi_m": headline["rmse_multi_m"],
        "rmse_multi_dlt_m": headline["rmse_multi_dlt_m"],
        "max_multi_m": headline["max_multi_m"],
        "rmse_all_bound_m": headline["rmse_all_bound_m"],
        "seen_share": headline["seen_share"],
        "first_bound_s": headline["first_bound_s"],
        "mislabelled_positions": headline["mislabelled_positions"],
        "rel_err_single_pct": headline["rel_err_single_pct"],
        "identity_swaps": headline["identity_swaps"],
        "observations_per_s": throughput["tracker_per_cpu_s"],
        "latency_p50_ms": node.get("p50_ms"),
        "latency_p99_ms": node.get("p99_ms"),
        "latency_received_p50_ms": node.get("received", {}).get("p50_ms"),
        "latency_received_p99_ms": node.get("received", {}).get("p99_ms"),
        "latency_capture_received": _capture_received(real),
        "accuracy_source": "rendered" if real is not None else "synthetic",
        "settings": {
            "duration_s": duration_s,
            "single_s": single_s,
            "latency_s": latency_s,
            "real_s": real_s,
            "real_single_s": real_single_s,
            "received_s": received_s,
            "step_time": step_time,
            "seed": seed,
        },
        "synthetic": synthetic,
        "real_chain": real,
        "throughput": throughput,
        "latency": latency,
        "targets": TARGETS,
    }


def _capture_received(real: dict[str, Any] | None) -> dict[str, Any] | None:
    """Per pipeline, capture -> position received p50 and p99 (ms) over Zenoh."""
    received = (real or {}).get("received") or {}
    return {
        name: {k: received[name]["received"][k] for k in ("p50_ms", "p99_ms")}
        for name in PIPELINES
        if name in received
    } or None


def received_lines(received: dict[str, Any] | None) -> list[str]:
    """Capture -> position received of both pipelines over Zenoh, with the parts it is made
    of (p50 / p99 / mean over the top 1 % of the total)."""
    if not received or set(PIPELINES) - set(received):
        return []
    pipes = {name: received[name] for name in PIPELINES}
    out = [
        "  capture -> position received over Zenoh (each message published at its frame's "
        f"readout + the camera step's {received['step_time']} time; a fusion node process; "
        f"{received['scheduling']}):",
        f"    {'':46} {'per-frame':>20} {'bracket':>20}",
    ]

    def row(name: str, cell) -> None:
        out.append(f"    {name:46} {cell(pipes['frame']):>20} {cell(pipes['bracket']):>20}")

    def lat(r: dict[str, Any]) -> str:
        return f"{_fmt(r['p50_ms'], digits=1)} / {_fmt(r['p99_ms'], digits=1)} ms"

    row("capture -> received p50 / p99", lambda p: lat(p["received"]))
    row("capture -> position put p50 / p99", lambda p: lat(p["published"]))
    row("positions (not split into parts)", lambda p: f"{p['positions']} ({p['unsplit']})")
    out.append("    its parts, ms: p50 / p99 / mean in the top 1 %")
    for name, title in (*PARTS, ("total", "total")):
        row(
            f"  {title}",
            lambda p, n=name: (
                "/".join(f"{p['parts'][n][k]:.1f}" for k in ("p50_ms", "p99_ms", "tail_mean_ms"))
                if n in p["parts"]
                else "-"
            ),
        )
    out.append("    target, per-frame: capture -> received p50 <= 20 ms, p99 <= 30 ms")
    return out


def pipelines_lines(real: dict[str, Any]) -> list[str]:
    """The per-frame and the bracket pipeline on the same rendered frames, side by side: with
    the camera steps' measured times, and with every message on time."""
    out = []
    for key, title in (
        ("pipelines", "camera steps' times as measured here"),
        ("pipelines_on_time", "each message published as its last frame is read out"),
    ):
        out += _pipeline_table(real.get(key) or {}, title)
    return out


def _pipeline_table(pipes: dict[str, Any], title: str) -> list[str]:
    if set(pipes) != {"frame", "bracket"}:
        return []

    def lat(p: dict[str, Any], key: str) -> str:
        v = p[key]
        return f"{_fmt(v['p50_ms'], digits=1)} / {_fmt(v['p99_ms'], digits=1)} ms"

    rows = [
        ("positions per s per camera", lambda p: f"{p['positions_per_s_per_camera']:.1f}"),
        ("3D RMS, >= 2 cameras", lambda p: f"{_fmt(p['rmse_multi_m'], 1e3)} mm"),
        ("1 camera, error / range", lambda p: f"{_fmt(p['rel_err_single_pct'])} %"),
        ("identity swaps", lambda p: str(p["identity_swaps"])),
        ("capture -> published p50/p99", lambda p: lat(p, "latency_published")),
        ("  sensor + fusion only", lambda p: lat(p, "latency_published_sensor_and_fusion")),
        ("  sensor (mid-exposure -> read out)", lambda p: lat(p["latency_parts"], "sensor")),
        ("  camera step (measured here)", lambda p: lat(p["latency_parts"], "camera_step")),
        ("  fusion step (measured here)", lambda p: lat(p["latency_parts"], "fusion_step")),
    ]
    frame, bracket = (pipes[n]["positions_per_s_per_camera"] for n in ("frame", "bracket"))
    ratio = frame / bracket if bracket else None
    out = [f"  pipelines on the same frames, {title} (per-frame: {_fmt(ratio)}x the positions):"]
    out.append(f"    {'':36} {'per-frame':>20} {'bracket':>20}")
    for name, cell in rows:
        out.append(f"    {name:36} {cell(pipes['frame']):>20} {cell(pipes['bracket']):>20}")
    return out


def _fmt(value: float | None, scale: float = 1.0, digits: int = 2) -> str:
    return "-" if value is None else f"{value * scale:.{digits}f}"


def format_fusion_bench(result: dict[str, Any]) -> str:
    """A human-readable report of :func:`run_fusion_bench`."""
    s = result["settings"]
    lines = [
        f"fusion bench, simulated room {result.get('room', 'demo')} "
        f"({result.get('cameras', 4)} cameras, {result.get('robots', 3)} robots)"
    ]

    def accuracy(title: str, r: dict[str, Any]) -> None:
        lines.append(title)
        lines.append(
            f"  3D RMS, >= 2 cameras   {_fmt(r['rmse_multi_m'], 1e3)} mm"
            f"   (DLT of the same observations {_fmt(r['rmse_multi_dlt_m'], 1e3)} mm, "
            f"mean time gap {_fmt(r['dlt_mean_gap_ms'])} ms)   target <= 5 mm"
        )
        lines.append(f"  max error, >= 2 cams   {_fmt(r['max_multi_m'], 1e3)} mm")
        lines.append(
            "                         other cameras' spots interpolated to each spot's time: "
            f"DLT {_fmt(r['rmse_multi_dlt_interpolated_m'], 1e3)} mm, point solver "
            f"{_fmt(r['rmse_multi_snapshot_m'], 1e3)} mm"
        )
        lines.append(
            f"  3D RMS, every bound    {_fmt(r['rmse_all_bound_m'], 1e3)} mm   (p99 "
            f"{_fmt(r['p99_all_bound_m'], 1e3)} mm; with those one camera saw, e.g. first "
            "after an IRED's off slot)"
        )
        lines.append(
            f"  1 camera               {_fmt(r['rel_err_single_pct'])} % of the distance"
            f"   ({r['single_positions']} positions)   target <= 1.5 %"
        )
        lines.append(
            f"  identity swaps         {r['identity_swaps']}   (mislabelled positions "
            f"{r['mislabelled_positions']}; {r['bound_positions']}/{r['positions']} positions "
            f"bound; first bound at {r['first_bound_s']} s)   target 0"
        )
        seen = ", ".join(f"{k} {100 * v:.1f} %" for k, v in r["seen_share"].items())
        lines.append(f"  seen when in view      {seen}")

    if result["real_chain"] is not None:
        real = result["real_chain"]
        accuracy(
            f"rendered frames -> calibrated camera steps -> fusion (the headline figures; "
            f"{s['real_s']:g} s every camera + {s['real_single_s']:g} s one camera at a time, "
            f"{real['brackets_per_s']:.1f} brackets/s in all):",
            real,
        )
        lines.append(f"  spot flags             {real['spot_flags']}")
        lines += pipelines_lines(real)
        lines += received_lines(real.get("received"))
    accuracy(
        f"synthetic observations (projected IREDs with 0.1 px and 1 % range noise; "
        f"{s['duration_s']:g} s all cameras + {s['single_s']:g} s one camera at a time):",
        result["synthetic"],
    )
    t = result["throughput"]
    lines.append("throughput, one core (spots per CPU second; wall in brackets):")
    for name, title in (
        ("tracker", "association + update"),
        ("node_path", "decode, fuse, name, encode"),
        ("codec", "baseline: JSON decode + encode only"),
    ):
        lines.append(
            f"  {title:36s} {t[f'{name}_per_cpu_s']:9.0f}/s  ({t[f'{name}_per_wall_s']:.0f}/s)"
        )
    lines.append("    target: association + update >= 20000/s")
    latency = result["latency"]
    if latency is not None:
        lines.append(
            f"latency over Zenoh ({latency['endpoint']}; {latency['scheduling']} scheduling):"
        )
        for part, title in (
            (None, "observation published -> position published (Zenoh timestamp at the put)"),
            ("received", "observation published -> position received here (one hop further)"),
        ):
            lines.append(f"  {title}")
            for name, who in (
                ("node", "through the fusion node"),
                ("relay", "baseline: relay"),
                ("floor", "floor: node, no fusion"),
            ):
                if name not in latency:
                    continue
                r = latency[name] if part is None else latency[name][part]
                lines.append(
                    f"    {who:24s} p50 {_fmt(r['p50_ms'], digits=3)} ms  p99 "
                    f"{_fmt(r['p99_ms'], digits=3)} ms  max {_fmt(r['max_ms'], digits=3)} ms  "
                    f"({r['samples']} samples)"
                )
        stages = latency["node"].get("stages", {})
        if stages.get("samples"):
            lines.append(
                "  where the node's time goes (observation published -> first position put; "
                f"{stages['samples']} observations):"
            )
            hot = result["throughput"].get("hot", {})
            paused = result["throughput"].get("after_pause", {})
            pause_ms = 1e3 * paused.get("pause_s", 0.0)
            lines.append(
                f"    {'part':48s}   p50 ms   p99 ms   mean in the top 1 %   hot p50 ms   "
                f"after {pause_ms:.0f} ms idle"
            )
            for name, title in (*STAGE_PARTS, ("total", "total")):
                r = stages[name]
                figures = f"{r['p50_ms']:8.3f} {r['p99_ms']:8.3f} {r['tail_mean_ms']:8.3f}"
                if f"{name}_p50_ms" in hot:
                    figures += f"{'':13s}{hot[f'{name}_p50_ms']:8.3f}"
                    if f"{name}_p50_ms" in paused:
                        figures += f"{'':6s}{paused[f'{name}_p50_ms']:8.3f}"
                lines.append(f"    {title:48s} {figures}")
            if hot:
                lines.append(
                    "    (hot: the same parts back to back in a loop, the bench's throughput "
                    "traffic; after idle: the same, each observation after a pause, in which "
                    "the machine's other work takes the CPU's caches; the node's own above)"
                )
            lines.append(
                f"    the node's callbacks were running {100 * stages['busy_share']:.0f} % of "
                "the time (one observation at a time)"
            )
            g = stages["gc"]
            lines.append(
                f"    garbage collection inside callbacks: {g['pauses']} pauses, longest "
                f"{g['max_ms']:.3f} ms, {g['tail_mean_ms']:.3f} ms on average in the top 1 %"
            )
            lines.append(
                f"    ratio of p99s, node / relay: {_fmt(latency['p99_ratio'])}   target <= 1.5"
            )
            each = latency.get("turn_p99_ratios") or []
            if len(each) > 1:
                known = [r for r in each if r is not None]
                lines.append(
                    f"    the legs took {len(each)} turns, node, relay and floor in alternate "
                    f"order; each turn's ratio {', '.join(_fmt(r) for r in each)} (median "
                    f"{_fmt(statistics.median(known) if known else None)})"
                )
            if latency.get("floor_p99_ratio") is not None:
                floors = latency.get("floor_turn_p99_ratios") or []
                lines.append(
                    f"    ratio of p99s, floor / relay: {_fmt(latency['floor_p99_ratio'])} (the "
                    "node without its fusion step: decode, checks, one position put; each turn "
                    f"{', '.join(_fmt(r) for r in floors)})"
                )
        legs = [n for n in ("node", "relay", "floor") if n in latency]
        cpu = {name: latency[name].get("cpu") for name in legs}
        if all(cpu.values()):
            lines.append(
                "  the machine's CPU time while the legs ran (steal: taken by the hypervisor; "
                "busy: used here):"
            )
            for name in legs:
                c, who = cpu[name], f"the {name}'s turns"
                lines.append(
                    f"    {who:24s} steal {100 * c['steal']:3.0f} %  idle "
                    f"{100 * c['idle']:3.0f} %  busy {100 * c['busy']:3.0f} %"
                )
        if "dropped" in latency["node"]:
            lines.append(f"  node dropped           {latency['node']['dropped'] or 'nothing'}")
        lines.append("    target: observation published -> position published p99 <= 2 ms")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- command


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``space bench fusion``."""
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.add_argument(
        "--config",
        type=room_path,
        default=EXAMPLE_ROOM,
        help="room TOML, or a room shipped with the package: example, hall (16 cameras, "
        "12 robots; with --real-s 0)",
    )
    parser.add_argument("--duration-s", type=float, default=60.0, help="synthetic, all cameras")
    parser.add_argument("--single-s", type=float, default=20.0, help="synthetic, one at a time")
    parser.add_argument("--latency-s", type=float, default=20.0, help="Zenoh part; 0 skips it")
    parser.add_argument(
        "--latency-turns",
        type=int,
        default=4,
        help="the Zenoh part's node and relay take turns this many times each (4 s a turn "
        "at least)",
    )
    parser.add_argument(
        "--real-s", type=float, default=60.0, help="rendered frames, every camera; 0 skips them"
    )
    parser.add_argument(
        "--real-single-s", type=float, default=20.0, help="rendered, one camera at a time"
    )
    parser.add_argument(
        "--received-s",
        type=float,
        default=20.0,
        help="rendered messages published in real time over Zenoh to a fusion node, capture "
        "-> position received; 0 skips it",
    )
    parser.add_argument(
        "--step-time",
        choices=("cpu", "wall"),
        default="cpu",
        help="the camera step's time each rendered message is published after: its CPU time "
        "(default) or its wall time as measured while rendering",
    )
    parser.add_argument("--workers", type=int, default=2, help="processes rendering frames")
    parser.add_argument("--seed", type=int, default=2024)
    parser.add_argument("--workdir", type=Path, default=None, help="keep (and reuse) files here")


def run(args: argparse.Namespace) -> int:
    """``space bench fusion [--json]``."""
    result = run_fusion_bench(
        args.config,
        duration_s=args.duration_s,
        single_s=args.single_s,
        latency_s=args.latency_s,
        real_s=args.real_s,
        real_single_s=args.real_single_s,
        workers=args.workers,
        seed=args.seed,
        workdir=args.workdir,
        received_s=args.received_s,
        step_time=args.step_time,
        latency_turns=args.latency_turns,
    )
    print(json.dumps(result) if args.json else format_fusion_bench(result))
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "--relay":
        relay_main(sys.argv[2], sys.argv[3], int(sys.argv[4]))
        sys.exit(0)
    from space.runtime import run_module

    sys.exit(run_module("space bench fusion", __doc__.splitlines()[0], add_arguments, run))
