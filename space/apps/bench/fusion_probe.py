"""The fusion node with a stopwatch, for the fusion bench's latency decomposition.

``python -m space.apps.bench.fusion_probe STAGES.npy --config ROOM.toml ...`` runs the fusion
node (``space fusion``, the same code, options and process) and records, for every
observation it fused, the wall-clock times (``time.time_ns``, the clock the bench stamps its
sends with) at which its fusing started (``FusionNode.fuse``, on the node's fusing thread once
the observation leaves its input queue; "callback" below), the fusion step started (the message
decoded and checked), the step made its first position (which the node then encodes and puts
at once, before the step makes the rest: "stepped" and "publish" below are that moment), and
the callback ended,
with the garbage collector's pauses inside the callback, and the time the transport's callback
heard it (the node's own arrival stamp, which ``FusionNode.on_observation`` queues with it);
written to STAGES.npy (:data:`STAGES`, one row per observation) when the node stops.
Recording costs a few clock reads per observation.

``python -m space.apps.bench.fusion_probe --floor STAGES.npy ...`` runs the same node with the
fusion step left out (:func:`floor_step`): every observation is received, decoded and checked
as the node does, and one position is made from it, encoded and put. What that costs beside
the relay is the floor of a node that reads its messages in this language, below which the
fusion's own work cannot bring the node.
"""

from __future__ import annotations

import gc
import sys
import threading
import time
from pathlib import Path

import numpy as np

# Columns of the recorded array: the observation's timestamp_ns, then wall-clock ns.
STAGES = (
    "timestamp_ns", "callback_ns", "step_ns", "stepped_ns", "publish_ns", "done_ns", "gc_ns",
    "heard_ns",
)  # fmt: skip


FLOOR_COVARIANCE_M2 = [[1e-6, 0.0, 0.0], [0.0, 1e-6, 0.0], [0.0, 0.0, 1e-6]]


def floor_step(step, observation, publish=None) -> list:
    """In place of ``FusionStep.__call__``: one unbound position at the observation's camera
    centre, at its capture time, handed to ``publish`` and returned; no fusion."""
    from space.messages import fused_position

    centre = list(step.cameras[observation.camera].centre_m.tolist())
    position = fused_position(
        step.room, "track-1", 1, observation.timestamp_ns, centre, FLOOR_COVARIANCE_M2,
        [0.0, 0.0, 0.0], (observation.camera,), False,
    )  # fmt: skip
    if publish is not None:
        publish(position)
    return [position]


def install(*, floor: bool = False) -> list[tuple[int, ...]]:
    """Wrap the fusion node's callback, step and publishing with clock reads; returns the
    list the rows are appended to. ``floor``: the step replaced by :func:`floor_step`."""
    from space.fusion.step import FusionStep
    from space.nodes import fusion

    rows: list[tuple[int, ...]] = []
    local = threading.local()
    fuse, publish, step = (
        fusion.FusionNode.fuse,
        fusion.FusionNode._publish_one,
        floor_step if floor else FusionStep.__call__,
    )

    def timed_fuse(self, key: str, payload: bytes, now_ns: int) -> None:
        # now_ns: the node's clock (wall time in ``space fusion``) as its callback heard it
        local.stages = stages = {"callback_ns": time.time_ns(), "gc_ns": 0, "heard_ns": now_ns}
        fuse(self, key, payload, now_ns)
        if "publish_ns" in stages:
            stages["done_ns"] = time.time_ns()
            rows.append(tuple(stages.get(name, 0) for name in STAGES))
        local.stages = None

    def timed_step(self, observation, publish=None):
        stages = getattr(local, "stages", None)
        if stages is not None:
            stages["timestamp_ns"] = observation.timestamp_ns
            stages["step_ns"] = time.time_ns()
        out = step(self, observation, publish)
        if stages is not None and "stepped_ns" not in stages:
            stages["stepped_ns"] = time.time_ns()
        return out

    def timed_publish(self, position) -> None:
        stages = getattr(local, "stages", None)
        if stages is not None and "publish_ns" not in stages:
            now = time.time_ns()
            stages.setdefault("stepped_ns", now)  # the step's first position (or its end)
            stages["publish_ns"] = now
        publish(self, position)

    collecting: dict[int, int] = {}

    def on_gc(phase: str, info: dict) -> None:
        stages = getattr(local, "stages", None)
        if stages is None:
            return
        if phase == "start":
            collecting[threading.get_ident()] = time.time_ns()
        else:
            began = collecting.pop(threading.get_ident(), None)
            if began is not None:
                stages["gc_ns"] += time.time_ns() - began

    fusion.FusionNode.fuse = timed_fuse
    fusion.FusionNode._publish_one = timed_publish
    FusionStep.__call__ = timed_step
    gc.callbacks.append(on_gc)
    return rows


def main(argv: list[str]) -> int:
    """Run the fusion node with ``argv[1:]``, then write the stages to ``argv[0]``; with
    ``--floor`` first, the node without its fusion step (see the module notes)."""
    floor = bool(argv) and argv[0] == "--floor"
    argv = argv[1:] if floor else argv
    out = Path(argv[0])
    rows = install(floor=floor)
    from space.nodes import fusion

    code = fusion._cli(argv[1:])
    np.save(out, np.array(rows, dtype=np.int64).reshape(-1, len(STAGES)))
    return code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
