"""Robot identity from IRED codes: binding tracks to robots, never swapping them.

Each robot's IRED follows its code, e.g. "11011101": bit k is lit during [k·T, (k+1)·T) of
the shared clock (T the identity cycle), repeating. Per track and code slot the decoder counts
the camera brackets that saw it (a spot was associated) and those that expected it (it
projected into the camera's image, facing it) but saw nothing. A slot reads 1 when enough of
its brackets saw the track, 0 when some expected it and none saw it, nothing otherwise;
brackets within ``guard_s`` of a slot boundary are ignored (their frames may straddle the
switch).

A track is bound to a robot when, over at least ``identity_bind_cycles`` read slots (and one
period of the codes), one code explains the readings within ``max_mismatch_fraction`` and beats
every other code by ``min_margin_slots`` mismatches, and that robot is not bound to another live
track. A binding lasts as long as the track; until then the track is named ``track-<n>``. Bound
tracks also tell the tracker when their IRED is off, so a nearby robot's spot cannot be taken
for theirs.

Current-level codes (``levels=True``): the IRED is never dark; a 1 bit drives it at the
room's first level, a 0 bit at the second. A slot then reads from the brightness instead of
from seen/unseen, two ways: the level the geometry decided for the track's spots (the
tracker's association, where two or more cameras fix the distance), and, per camera, the
change of the spot's log range at the first level between two consecutive slots, at a nearly
unchanged distance: a rise by about the log ratio of the two levels' ranges is a 1 followed by
a 0, a fall the opposite, no change the same bit twice (which carries a reading on to the
neighbouring slot). Brackets across a slot boundary say nothing (the tracker leaves their
levels out). Binding then runs as for on/off codes, with the same margins, and a bound track
tells the tracker its level in each slot (``level_of``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from space.config import FusionParams
from space.fusion.errors import FusionError
from space.fusion.tracker import Association


@dataclass(frozen=True)
class IdentityConfig:
    """Decoder parameters. Those the room's ``[fusion]`` section sets carry its key names,
    units and defaults (:class:`~space.config.FusionParams`, the one place that defines them):
    ``identity_cycle_ns`` code slot length T; ``identity_bind_cycles`` read slots before
    binding (never fewer than one code period). ``guard_s`` ignored margin at slot
    boundaries; ``max_mismatch_fraction`` tolerated misreads; ``min_margin_slots`` lead over
    the second-best code; ``min_seen_fraction`` of a slot's brackets that must see a track for
    a 1; ``history_slots`` slots of evidence kept per track."""

    identity_cycle_ns: int = FusionParams.identity_cycle_ns
    guard_s: float = 0.02
    identity_bind_cycles: int = FusionParams.identity_bind_cycles
    max_mismatch_fraction: float = 0.15
    min_margin_slots: int = 2
    min_seen_fraction: float = 0.2
    history_slots: int = 64

    @property
    def cycle_s(self) -> float:
        """The code slot length T in seconds."""
        return self.identity_cycle_ns / 1e9

    def __post_init__(self) -> None:
        if self.identity_cycle_ns <= 0:
            raise FusionError(
                f"identity config: identity_cycle_ns must be > 0, got {self.identity_cycle_ns}"
            )
        if not 0 <= self.guard_s < self.cycle_s / 2:
            raise FusionError(
                f"identity config: guard_s must be in [0, cycle_s/2), got {self.guard_s}"
            )
        if self.identity_bind_cycles < 1:
            raise FusionError("identity config: identity_bind_cycles must be >= 1")
        if not 0 <= self.max_mismatch_fraction < 0.5:
            raise FusionError("identity config: max_mismatch_fraction must be in [0, 0.5)")
        if not 0 < self.min_seen_fraction <= 1:
            raise FusionError("identity config: min_seen_fraction must be in (0, 1]")
        if self.min_margin_slots < 1 or self.history_slots < 1:
            raise FusionError("identity config: min_margin_slots and history_slots must be >= 1")


RISE_FRACTION = 0.6  # of the log range ratio: a change of level between two slots
SAME_FRACTION = 0.35  # below it: the same level in both


def longest_off_s(code: str, cycle_s: float) -> float:
    """Longest time (s) an IRED with ``code`` stays off, the code repeating."""
    if "1" not in code:
        return math.inf
    doubled = code + code
    return max(len(run) for run in doubled.split("1")) * cycle_s


class IdentityDecoder:
    """Binds tracks to robots from their IRED codes (``codes``: robot id -> "1101...")."""

    def __init__(
        self,
        codes: Mapping[str, str],
        config: IdentityConfig = IdentityConfig(),
        *,
        levels: bool = False,
    ):
        self.config = config
        self._codes = dict(codes)
        for robot, code in self._codes.items():
            if not code or set(code) - {"0", "1"} or ("1" not in code and not levels):
                raise FusionError(
                    f"identity: robot {robot!r} code {code!r} must be 0s and 1s with at least one 1"
                )
        self._period = math.lcm(*(len(c) for c in self._codes.values())) if self._codes else 1
        self._robots = list(self._codes)
        self._row = {robot: i for i, robot in enumerate(self._robots)}
        self._bits = np.array(
            [
                [c == "1" for c in code * (self._period // len(code))]
                for code in self._codes.values()
            ],
            dtype=bool,
        ).reshape(len(self._robots), self._period)
        self._check_distinct()
        self.levels = levels
        self._min_slots = max(config.identity_bind_cycles, self._period)
        self._cycle_ns = float(config.identity_cycle_ns)
        self._guard = config.guard_s / config.cycle_s
        # per track: slot -> [seen brackets, expected-but-unseen brackets]
        self._evidence: dict[int, dict[int, list[int]]] = {}
        self._decided_slot: dict[int, int] = {}
        self._bound: dict[int, str] = {}
        self._track_of: dict[str, int] = {}
        self._latest_slot = -(2**62)
        # level codes, per track: slot -> [votes for level 0, votes for level 1]
        self._votes: dict[int, dict[int, list[int]]] = {}
        # per track: (slot, camera) -> [sum of ln range at level 0, sum of ln ratio, count]
        self._bright: dict[int, dict[tuple[int, str], list[float]]] = {}

    def _check_distinct(self) -> None:
        for i in range(len(self._robots)):
            for j in range(i + 1, len(self._robots)):
                distance = int(np.sum(self._bits[i] != self._bits[j]))
                if distance < self.config.min_margin_slots:
                    raise FusionError(
                        f"identity: codes of robots {self._robots[i]!r} and {self._robots[j]!r} "
                        f"differ in {distance} slot(s); at least {self.config.min_margin_slots} "
                        "are needed to tell them apart"
                    )

    # -- queries ---------------------------------------------------------------------------

    def robot_of(self, track_id: int) -> str | None:
        """The robot a track is bound to, if any."""
        return self._bound.get(track_id)

    def name(self, track_id: int) -> str:
        """The robot id of a bound track, else ``track-<n>``."""
        return self._bound.get(track_id) or f"track-{track_id}"

    @property
    def bindings(self) -> dict[int, str]:
        """Track id -> robot id of every bound live track."""
        return dict(self._bound)

    def slot(self, timestamp_ns: int) -> tuple[int, bool]:
        """Absolute code slot of ``timestamp_ns`` and whether it is clear of the boundaries."""
        position = timestamp_ns / self._cycle_ns
        slot = math.floor(position)
        fraction = position - slot
        return slot, self._guard <= fraction <= 1.0 - self._guard

    def known_off(self, track_ids: np.ndarray, timestamp_ns: int) -> np.ndarray:
        """(T,) bool: True where a bound track's IRED is off at ``timestamp_ns`` by its code
        (never within the guard of a slot boundary). The tracker's ``known_off`` hook."""
        out = np.zeros(len(track_ids), dtype=bool)
        if not self._bound or self.levels:
            return out
        slot, clear = self.slot(timestamp_ns)
        if not clear:
            return out
        phase = slot % self._period
        for k, track_id in enumerate(track_ids.tolist()):
            robot = self._bound.get(track_id)
            if robot is not None:
                out[k] = not self._bits[self._row[robot], phase]
        return out

    def level_of(self, track_ids: np.ndarray, timestamp_ns: int) -> list[int | None]:
        """Per track, the level index (0 for a 1 bit, 1 for a 0 bit) a bound track's IRED
        has at ``timestamp_ns`` by its code, None for unbound tracks and on/off codes. The
        tracker's ``level_of`` hook (it asks only of brackets clear of slot boundaries)."""
        if not self._bound or not self.levels:
            return [None] * len(track_ids)
        phase = math.floor(timestamp_ns / self._cycle_ns) % self._period
        out: list[int | None] = []
        for track_id in track_ids.tolist():
            robot = self._bound.get(track_id)
            out.append(None if robot is None else int(not self._bits[self._row[robot], phase]))
        return out

    # -- evidence --------------------------------------------------------------------------

    def observe(self, association: Association) -> list[tuple[int, str]]:
        """Take one bracket's association; returns the (track id, robot id) bindings it made."""
        for track_id in association.died:
            self.forget(track_id)
        slot, clear = self.slot(association.timestamp_ns)
        if self.levels:
            self._count_levels(association, slot)
        elif clear:
            for track_id in association.seen:
                self._count(track_id, slot, 0)
            for track_id in association.expected:
                self._count(track_id, slot, 1)
        made = []
        if slot > self._latest_slot:
            self._latest_slot = slot
            for track_id in list(self._votes if self.levels else self._evidence):
                if track_id not in self._bound and self._decided_slot.get(track_id) != slot:
                    self._decided_slot[track_id] = slot
                    robot = self._decide(track_id, slot)
                    if robot is not None:
                        self._bound[track_id] = robot
                        self._track_of[robot] = track_id
                        made.append((track_id, robot))
        return made

    def bind(self, track_id: int, robot: str) -> bool:
        """Bind a live track to ``robot`` without reading its code (identities restored from
        a snapshot); False, and nothing changes, if the robot is unknown or already bound, or
        the track is."""
        if robot not in self._row or robot in self._track_of or track_id in self._bound:
            return False
        self._bound[track_id] = robot
        self._track_of[robot] = track_id
        return True

    def forget(self, track_id: int) -> None:
        """Drop a dead track's evidence and binding (its robot may bind again)."""
        self._evidence.pop(track_id, None)
        self._votes.pop(track_id, None)
        self._bright.pop(track_id, None)
        self._decided_slot.pop(track_id, None)
        robot = self._bound.pop(track_id, None)
        if robot is not None and self._track_of.get(robot) == track_id:
            del self._track_of[robot]

    def _count(self, track_id: int, slot: int, which: int) -> None:
        slots = self._evidence.setdefault(track_id, {})
        counts = slots.get(slot)
        if counts is None:
            counts = slots[slot] = [0, 0]
            if len(slots) > self.config.history_slots:
                del slots[min(slots)]
        counts[which] += 1

    def _count_levels(self, association: Association, slot: int) -> None:
        """Take a bracket's level readings (the tracker's ``Association.levels``)."""
        history = self.config.history_slots
        for track_id, decided, log_range, log_ratio in association.levels:
            votes = self._votes.setdefault(track_id, {})
            counts = votes.get(slot)
            if counts is None:
                counts = votes[slot] = [0, 0]
                if len(votes) > history:
                    del votes[min(votes)]
            if decided >= 0:
                counts[decided] += 1
            bright = self._bright.setdefault(track_id, {})
            key = (slot, association.camera_id)
            sums = bright.get(key)
            if sums is None:
                sums = bright[key] = [0.0, 0.0, 0]
                if len(bright) > 4 * history:
                    del bright[min(bright)]
            sums[0] += log_range
            sums[1] += log_ratio
            sums[2] += 1

    def _level_readings(self, track_id: int, before_slot: int) -> dict[int, bool]:
        """A level-coded track's read slots before ``before_slot``: slot -> bit."""
        votes: dict[int, list[int]] = {}
        for slot, (zero, one) in self._votes.get(track_id, {}).items():
            if slot < before_slot and (zero or one):
                votes[slot] = [zero, one]
        same: list[tuple[int, int]] = []
        means = {
            key: (sums[0] / sums[2], sums[1] / sums[2])
            for key, sums in self._bright.get(track_id, {}).items()
            if key[0] < before_slot
        }
        for (slot, camera), (level_now, ratio) in means.items():
            before = means.get((slot - 1, camera))
            if before is None or not ratio > 0:
                continue
            change = (level_now - before[0]) / ratio
            if change > RISE_FRACTION:  # dimmer: the first level, then the second
                pairs = ((slot - 1, 0), (slot, 1))
            elif change < -RISE_FRACTION:
                pairs = ((slot - 1, 1), (slot, 0))
            else:
                if abs(change) < SAME_FRACTION:
                    same.append((slot - 1, slot))
                continue
            for s, level in pairs:
                votes.setdefault(s, [0, 0])[level] += 1
        bits = {s: one < zero for s, (zero, one) in votes.items() if zero != one}
        for _ in range(len(same)):  # carry readings along unchanged neighbours
            grew = False
            for a, b in same:
                if a in bits and b not in bits:
                    bits[b], grew = bits[a], True
                elif b in bits and a not in bits:
                    bits[a], grew = bits[b], True
            if not grew:
                break
        return bits

    def readings(self, track_id: int, before_slot: int) -> tuple[np.ndarray, np.ndarray]:
        """A track's read slots before ``before_slot``: absolute slots (K,) and bits (K,)."""
        if self.levels:
            read = self._level_readings(track_id, before_slot)
            order = sorted(read)
            return np.array(order, dtype=np.int64), np.array([read[s] for s in order], dtype=bool)
        slots, bits = [], []
        for slot, (seen, unseen) in sorted(self._evidence.get(track_id, {}).items()):
            if slot >= before_slot:
                continue
            if seen and seen >= self.config.min_seen_fraction * (seen + unseen):
                slots.append(slot)
                bits.append(True)
            elif not seen and unseen:
                slots.append(slot)
                bits.append(False)
        return np.array(slots, dtype=np.int64), np.array(bits, dtype=bool)

    def _decide(self, track_id: int, current_slot: int) -> str | None:
        if not self._robots:
            return None
        slots, bits = self.readings(track_id, current_slot)
        if slots.size < self._min_slots:
            return None
        mismatches = np.sum(self._bits[:, slots % self._period] != bits[None, :], axis=1)
        order = np.argsort(mismatches, kind="stable")
        best = int(order[0])
        if mismatches[best] > self.config.max_mismatch_fraction * slots.size:
            return None
        if (
            len(order) > 1
            and mismatches[order[1]] - mismatches[best] < self.config.min_margin_slots
        ):
            return None
        robot = self._robots[best]
        return None if robot in self._track_of else robot
