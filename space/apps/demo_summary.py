"""The demo's summary: fused positions scored against the simulated robots' true trajectories.

Pure functions over what the demo heard on the network (positions and the arrival times of
observations and positions) and the room configuration's trajectories; no I/O. Only the demo
reads the truth: the nodes it scores never see it.

Per robot, over the positions bound to its id: the 3D error against the true IRED position at
each position's ``timestamp_ns`` (RMS and 95th percentile, for positions fused from ≥ 2
cameras and from 1), when its identity was first bound, and how many bound positions are
``misidentified`` (more than ``swap_m`` from its truth and nearer another robot's). Coverage:
the share of the run's time in which the robot's track (also before it was identified: a
track keeps its number when bound) had a position fused from ≥ 2 cameras, and from exactly 1;
time is cut into ``bin_s`` slices, each counted by the most cameras of any position in it (an
IRED switched off by its identity code is not seen). Latency: from the arrival of an
observation to the arrival of the position its fusion published on it (a track's first
position stamped with the observation's time), both heard by one subscriber; beside it, the
scheduling each node reported (``SCHED_FIFO 10``, ``normal``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from space.config import RobotConfig
from space.messages import Position


@dataclass(frozen=True)
class ErrorStats:
    """RMS, 95th-percentile and largest 3D error (m) over ``samples`` positions (NaN when
    none)."""

    samples: int
    rmse_m: float
    p95_m: float
    max_m: float = math.nan

    @classmethod
    def of(cls, errors_m: Sequence[float] | np.ndarray) -> ErrorStats:
        e = np.asarray(errors_m, dtype=np.float64)
        if e.size == 0:
            return cls(0, math.nan, math.nan)
        return cls(
            int(e.size),
            float(np.sqrt(np.mean(e**2))),
            float(np.percentile(e, 95)),
            float(np.max(e)),
        )

    def to_json(self) -> dict[str, Any]:
        finite = self.samples > 0
        return {
            "rmse_m": self.rmse_m if finite else None,
            "p95_m": self.p95_m if finite else None,
            "max_m": self.max_m if finite else None,
            "samples": self.samples,
        }


@dataclass(frozen=True)
class RobotSummary:
    """One robot's figures (see the module notes)."""

    robot: str
    multi: ErrorStats
    single: ErrorStats
    seen_multi_share: float
    seen_single_share: float
    bound_after_s: float | None
    misidentified: int

    def to_json(self) -> dict[str, Any]:
        return {
            **self.multi.to_json(),
            "single_camera": self.single.to_json(),
            "seen_multi_share": self.seen_multi_share,
            "seen_single_share": self.seen_single_share,
            "identity_bound": self.bound_after_s is not None,
            "bound_after_s": self.bound_after_s,
            "misidentified": self.misidentified,
        }


@dataclass(frozen=True)
class Summary:
    """The whole run: per-robot figures, latency percentiles (ms; NaN when unmeasured), the
    simulated time covered and the wall time it took (s), counts heard, the recording, and
    the scheduling of each node that reported it (node -> ``SCHED_FIFO 10`` or ``normal``)."""

    robots: dict[str, RobotSummary]
    latency_p50_ms: float
    latency_p99_ms: float
    latency_samples: int
    simulated_s: float
    wall_s: float
    observations: dict[str, int]
    positions: int
    unbound_positions: int
    rrd: str
    notes: tuple[str, ...] = field(default=())
    scheduling: dict[str, str] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        def num(x: float) -> float | None:
            return None if math.isnan(x) else x

        return {
            "robots": {name: r.to_json() for name, r in self.robots.items()},
            "latency_p50_ms": num(self.latency_p50_ms),
            "latency_p99_ms": num(self.latency_p99_ms),
            "latency_samples": self.latency_samples,
            "simulated_s": self.simulated_s,
            "wall_s": self.wall_s,
            "observations": dict(self.observations),
            "positions": self.positions,
            "unbound_positions": self.unbound_positions,
            "rrd": self.rrd,
            "notes": list(self.notes),
            "scheduling": dict(self.scheduling),
        }


def true_positions_m(robots: Sequence[RobotConfig], timestamps_ns: np.ndarray) -> np.ndarray:
    """True IRED positions of ``robots`` at ``timestamps_ns`` (T,) -> (R, T, 3) m."""
    t_s = np.asarray(timestamps_ns, dtype=np.float64) * 1e-9
    out = np.empty((len(robots), t_s.size, 3))
    for i, robot in enumerate(robots):
        out[i] = robot.position_m(t_s).reshape(-1, 3)
    return out


def coverage(
    timestamps_ns: np.ndarray, cameras: np.ndarray, start_ns: int, end_ns: int, bin_s: float
) -> tuple[float, float]:
    """(share seen by ≥ 2 cameras, share seen by exactly 1) of [start_ns, end_ns) cut into
    ``bin_s`` slices, from positions at ``timestamps_ns`` (N,) fused from ``cameras`` (N,)."""
    bin_ns = round(bin_s * 1e9)
    bins = max(1, math.ceil((end_ns - start_ns) / bin_ns))
    best = np.zeros(bins, dtype=np.int64)
    index = (np.asarray(timestamps_ns, dtype=np.int64) - start_ns) // bin_ns
    keep = (index >= 0) & (index < bins)
    np.maximum.at(best, index[keep], np.asarray(cameras, dtype=np.int64)[keep])
    return float(np.mean(best >= 2)), float(np.mean(best == 1))


def latency_ms(
    observation_arrivals_ns: Mapping[int, int],
    position_arrivals: Iterable[tuple[int, int, int]],
) -> np.ndarray:
    """Latencies (ms) of the positions that answered an observation, from positions given as
    (track, timestamp_ns, arrival_ns) in arrival order: a track's first position stamped
    ``timestamp_ns`` is the one its fusion published on that observation, timed from the
    observation's first arrival. A later position of the track with the same stamp answered a
    later message that did not move the track's time (a per-frame observation older than the
    newest frame applied) and is left out, as are positions with no observation so stamped."""
    seen: set[tuple[int, int]] = set()
    out = []
    for track, stamp, arrived in position_arrivals:
        if (track, stamp) in seen or stamp not in observation_arrivals_ns:
            continue
        seen.add((track, stamp))
        out.append((arrived - observation_arrivals_ns[stamp]) / 1e6)
    return np.asarray(out, dtype=np.float64)


def summarise(
    robots: Sequence[RobotConfig],
    positions: Sequence[tuple[int, Position]],
    observation_arrivals_ns: Mapping[int, int],
    observations: Mapping[str, int],
    start_ns: int,
    end_ns: int,
    *,
    wall_s: float,
    rrd: str,
    bin_s: float = 0.1,
    swap_m: float = 0.1,
    notes: Sequence[str] = (),
    scheduling: Mapping[str, str] | None = None,
) -> Summary:
    """Score ``positions`` ((arrival_ns, Position), as heard) against ``robots``' trajectories
    over the run's simulated time [start_ns, end_ns)."""
    ids = [r.id for r in robots]
    track_robot = {p.track: p.robot for _, p in positions if p.identity_bound and p.robot in ids}
    bound = [p for _, p in positions if p.identity_bound and p.robot in ids]
    stamps = np.array([p.timestamp_ns for p in bound], dtype=np.int64)
    truth = true_positions_m(robots, stamps)  # (R, N, 3)
    measured = np.array([p.position_m for p in bound], dtype=np.float64).reshape(-1, 3)
    distances = np.linalg.norm(truth - measured[None], axis=2)  # (R, N)
    own = np.array([ids.index(p.robot) for p in bound], dtype=np.int64)
    n_cams = np.array([len(p.cameras) for p in bound], dtype=np.int64)
    summaries = {}
    for i, robot in enumerate(robots):
        mine = own == i
        errors = distances[i, mine]
        cams = n_cams[mine]
        nearest = np.argmin(distances[:, mine], axis=0)
        tracked = [p for _, p in positions if track_robot.get(p.track) == robot.id]
        multi_share, single_share = coverage(
            np.array([p.timestamp_ns for p in tracked], dtype=np.int64),
            np.array([len(p.cameras) for p in tracked], dtype=np.int64),
            start_ns, end_ns, bin_s,
        )  # fmt: skip
        first = stamps[mine].min() if mine.any() else None
        summaries[robot.id] = RobotSummary(
            robot=robot.id,
            multi=ErrorStats.of(errors[cams >= 2]),
            single=ErrorStats.of(errors[cams == 1]),
            seen_multi_share=multi_share,
            seen_single_share=single_share,
            bound_after_s=None if first is None else max(0.0, (int(first) - start_ns) / 1e9),
            misidentified=int(np.sum((nearest != i) & (errors > swap_m))),
        )
    lat = latency_ms(
        observation_arrivals_ns,
        [(p.track, p.timestamp_ns, a) for a, p in sorted(positions, key=lambda x: x[0])],
    )
    return Summary(
        robots=summaries,
        latency_p50_ms=float(np.percentile(lat, 50)) if lat.size else math.nan,
        latency_p99_ms=float(np.percentile(lat, 99)) if lat.size else math.nan,
        latency_samples=int(lat.size),
        simulated_s=max(0.0, (end_ns - start_ns) / 1e9),
        wall_s=wall_s,
        observations=dict(observations),
        positions=len(positions),
        unbound_positions=sum(1 for _, p in positions if not p.identity_bound),
        rrd=rrd,
        notes=tuple(notes),
        scheduling=dict(scheduling or {}),
    )


def _mm(x: float) -> str:
    return "—" if math.isnan(x) else f"{1e3 * x:.1f}"


def format_summary(summary: Summary) -> str:
    """The summary as a table for people."""
    head = (
        f"{'robot':<10} {'≥2 cams: RMS':>12} {'p95':>7} {'max':>7} {'n':>6}   {'1 cam: RMS':>10} "
        f"{'p95':>7} {'n':>5}   {'seen ≥2':>7} {'seen 1':>6}   identity"
    )
    lines = [
        f"simulated {summary.simulated_s:.1f} s of the room in {summary.wall_s:.1f} s "
        f"({summary.simulated_s / max(summary.wall_s, 1e-9):.2f}× real time); errors in mm "
        "against the simulated truth",
        "",
        head,
        "-" * len(head),
    ]
    for r in summary.robots.values():
        ident = "never bound" if r.bound_after_s is None else f"bound at {r.bound_after_s:.1f} s"
        if r.misidentified:
            ident += f", {r.misidentified} misidentified"
        lines.append(
            f"{r.robot:<10} {_mm(r.multi.rmse_m):>12} {_mm(r.multi.p95_m):>7} "
            f"{_mm(r.multi.max_m):>7} {r.multi.samples:>6}   {_mm(r.single.rmse_m):>10} "
            f"{_mm(r.single.p95_m):>7} "
            f"{r.single.samples:>5}   {100 * r.seen_multi_share:>6.0f}% "
            f"{100 * r.seen_single_share:>5.0f}%   {ident}"
        )
    obs = ", ".join(f"{c} {n}" for c, n in summary.observations.items())
    lines += [
        "",
        f"observations: {obs or 'none'}; positions: {summary.positions} "
        f"({summary.unbound_positions} of tracks not yet identified)",
    ]
    if summary.latency_samples:
        lines.append(
            f"latency observation -> position: p50 {summary.latency_p50_ms:.1f} ms, "
            f"p99 {summary.latency_p99_ms:.1f} ms ({summary.latency_samples} positions)"
        )
    else:
        lines.append("latency observation -> position: no positions to measure")
    if summary.scheduling:
        nodes = ", ".join(f"{name} {how}" for name, how in summary.scheduling.items())
        lines.append(f"scheduling: {nodes}")
    lines += [f"note: {n}" for n in summary.notes]
    lines.append(f"recording: {summary.rrd}  (open it with: rerun {summary.rrd})")
    return "\n".join(lines)
