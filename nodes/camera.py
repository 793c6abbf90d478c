"""The camera node: frame source -> per-bracket step -> observations on Zenoh.

``main`` wires a :class:`~space.sources.base.FrameSource`, a
:class:`~space.camera_step.CameraStep` built from the camera's calibration file and a
:class:`~space.transport.Transport`: on ``space/<room>/cameras/<camera>/observations``, one
``space.observation/1.2`` per frame as it is read out (the camera's ``observations = "frame"``:
:class:`~space.frame_step.FrameStep`) or one per bracket (``"bracket"``, the default); a
``space.camera_status/1`` about once a second (wall time) on ``.../status`` and, about once a
second of capture time, a preview of the bracket's longest exposure (PNG, at most 320 px
wide: :mod:`space.preview`) on ``.../preview`` for viewers.

Before its first bracket the node waits, up to ``NodeOptions.subscriber_wait_s`` (wall time),
until its transport reports a subscriber of its observations: a Zenoh session that has not yet
learnt of the room's subscribers drops what it publishes, and the first observation would be
lost. With nobody listening it warns once and runs all the same.

Faults never end the node: a source that cannot open, fails or disappears is retried with
exponential backoff (state ``retrying``; after ``reopen_after`` failed captures in a row it is
closed and opened again); frames the step cannot use (wrong size or type) count as errors with
state ``failed`` until good frames come again. Each error's one-line text is the status's
``last_error``. A replayed recording that ends stops the node (state ``stopped``).

``space camera --config ROOM.toml --camera ID`` runs it (:func:`add_arguments`, :func:`run`);
SIGINT and SIGTERM stop it cleanly within a second.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

from space.camera_step import CameraStep, StepResult, make_step
from space.config import RoomConfig, load_room
from space.credentials import identity
from space.errors import ConfigError, SpaceError
from space.frame_step import FrameStep
from space.messages import (
    CameraStatus,
    camera_status_key,
    encode,
    observations_key,
    preview_key,
)
from space.preview import preview_png
from space.runtime import setup_logging, sparse, stop_on_signals
from space.security import add_credentials_argument, session_security
from space.sources import Capture, FrameSource, SourceExhausted, make_source
from space.sources.base import check_image
from space.sources.clock import Clock, SimulatedClock, WallClock
from space.transport import Transport, open_transport

log = logging.getLogger("space.camera")


@dataclass(frozen=True)
class NodeOptions:
    """Status period (s, wall time), retry backoff (initial and largest wait, s, doubling),
    failed captures in a row before the source is reopened, an optional number of brackets
    after which the node ends (None: run until stopped), previews per second of capture
    time (0: none; a bracket's preview goes out when a period has passed since the last),
    and how long to wait for a subscriber of the observations before the first bracket (s,
    wall time; 0: only look)."""

    status_period_s: float = 1.0
    backoff_initial_s: float = 0.1
    backoff_max_s: float = 5.0
    reopen_after: int = 3
    max_brackets: int | None = None
    preview_hz: float = 1.0
    subscriber_wait_s: float = 3.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.preview_hz) and self.preview_hz >= 0):
            raise ConfigError(
                f"preview rate {self.preview_hz!r} Hz: must be >= 0 (0 sends no previews)"
            )
        if not (math.isfinite(self.subscriber_wait_s) and self.subscriber_wait_s >= 0):
            raise ConfigError(f"subscriber wait {self.subscriber_wait_s!r} s: must be >= 0")


@dataclass
class NodeStats:
    """Counters since start and the present state, as the status message reports them."""

    state: str = "retrying"
    frames: int = 0
    brackets: int = 0
    errors: int = 0
    last_error: str | None = None


BracketCallback = Callable[[list[Capture], StepResult], None]


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text if isinstance(exc, SpaceError) and text else f"{type(exc).__name__}: {text}"


class _Node:
    """The node's loop and its bookkeeping (see :func:`main`)."""

    def __init__(
        self,
        room: RoomConfig,
        camera_id: str,
        source: FrameSource,
        transport: Transport,
        clock: Clock,
        stop: threading.Event,
        options: NodeOptions,
        step: CameraStep,
        on_bracket: BracketCallback | None,
    ) -> None:
        self.room = room
        self.camera = room.camera(camera_id)
        self.source = source
        self.transport = transport
        self.clock = clock
        self.stop = stop
        self.options = options
        self.step = step
        self.on_bracket = on_bracket
        self.stats = NodeStats()
        self.frames = FrameStep(step) if self.camera.observations == "frame" else None
        self.obs_key = observations_key(room.room, camera_id)
        self.status_key = camera_status_key(room.room, camera_id)
        self.preview_key = preview_key(room.room, camera_id)
        self.next_preview_ns: int | None = None
        self.next_status = time.monotonic()
        self.backoff_s = options.backoff_initial_s
        self.failures = 0
        self.opened = False

    # --- status and errors -------------------------------------------------------------------

    def publish_status(self) -> None:
        s = self.stats
        status = CameraStatus(
            room=self.room.room,
            camera=self.camera.id,
            timestamp_ns=max(self.clock.now_ns(), 0),
            state=s.state,
            frames=s.frames,
            brackets=s.brackets,
            errors=s.errors,
            last_error=s.last_error,
            source=self.source.describe(),
        )
        try:
            self.transport.publish(self.status_key, encode(status))
        except Exception as exc:  # the network may be down; the node goes on
            log.warning("status not published: %s", _one_line(exc))
        self.next_status = time.monotonic() + self.options.status_period_s

    def status_due(self) -> None:
        if time.monotonic() >= self.next_status:
            self.publish_status()

    def error(self, exc: BaseException, state: str) -> None:
        s = self.stats
        s.errors += 1
        s.last_error = _one_line(exc)
        s.state = state
        if sparse(s.errors):
            log.warning("%s (%d errors so far)", s.last_error, s.errors)
        if not isinstance(exc, SpaceError):
            log.debug("unexpected error", exc_info=exc)

    def wait(self, seconds: float) -> None:
        """Wait ``seconds`` of wall time (or until stopped), publishing status when due."""
        deadline = time.monotonic() + seconds
        while not self.stop.is_set():
            now = time.monotonic()
            if now >= deadline:
                return
            self.status_due()
            self.stop.wait(min(deadline, self.next_status) - now)

    def back_off(self) -> None:
        self.publish_status()
        self.wait(self.backoff_s)
        self.backoff_s = min(2 * self.backoff_s, self.options.backoff_max_s)

    def failed(self, exc: BaseException, state: str) -> None:
        self.error(exc, state)
        self.failures += 1
        if self.failures >= self.options.reopen_after and self.opened:
            self.close_source()
        self.back_off()

    def close_source(self) -> None:
        self.opened = False
        try:
            self.source.close()
        except Exception as exc:
            self.error(exc, self.stats.state)

    def await_subscriber(self) -> None:
        """Wait (bounded, or until stopped) for a subscriber of the observations; one warning
        line if none comes, and the node goes on."""
        wait_s = self.options.subscriber_wait_s
        try:
            found = self.transport.wait_for_subscribers(self.obs_key, wait_s, stop=self.stop)
        except Exception as exc:  # the network may be down; the node goes on
            log.warning("camera %s: no subscriber check: %s", self.camera.id, _one_line(exc))
            return
        if not found and not self.stop.is_set():
            log.warning(
                "camera %s: no subscriber of %s within %g s; publishing anyway",
                self.camera.id,
                self.obs_key,
                wait_s,
            )

    # --- the loop ----------------------------------------------------------------------------

    def bracket(self) -> None:
        if self.frames is not None:
            self.frame_bracket(self.frames)
            return
        captures = self.source.capture_bracket(self.step.exposures_s)
        self.stats.frames += len(captures)
        try:
            for index, capture in enumerate(captures):
                check_image(
                    capture.image,
                    self.camera.resolution_px,
                    f"{self.source.describe()} frame {index} of the bracket",
                )
            result = self.step.process(
                [c.image for c in captures],
                [c.exposure_s for c in captures],
                [c.timestamp_ns for c in captures],
            )
        except (SpaceError, ValueError) as exc:
            raise _BadFrames(exc) from exc
        self.transport.publish(self.obs_key, encode(result.observation))
        self.stats.brackets += 1
        self.preview(captures)
        if self.on_bracket is not None:
            self.on_bracket(captures, result)

    def frame_bracket(self, frames: FrameStep) -> None:
        """One bracket, each frame published as it is read out (``observations = "frame"``).
        A source that keeps a recorded bracket together hands its frames over at once; they
        are then published one after another."""
        sequence, exposures = frames.begin()
        together = type(self.source).capture_bracket is not FrameSource.capture_bracket
        pending = self.source.capture_bracket(exposures) if together else None
        captures: list[Capture] = []
        for index, exposure in enumerate(exposures):
            capture = pending[index] if pending is not None else self.source.capture(exposure)
            captures.append(capture)
            self.stats.frames += 1
            try:
                check_image(
                    capture.image,
                    self.camera.resolution_px,
                    f"{self.source.describe()} frame {index} of the bracket",
                )
                outcome = frames.frame(
                    sequence, index, capture.image, capture.exposure_s, capture.timestamp_ns
                )
            except (SpaceError, ValueError) as exc:
                raise _BadFrames(exc) from exc
            if outcome.observation is not None:
                self.transport.publish(self.obs_key, encode(outcome.observation))
        self.stats.brackets += 1
        self.preview(captures)
        if outcome.bracket is not None and self.on_bracket is not None:
            self.on_bracket(captures, outcome.bracket)

    def preview(self, captures: list[Capture]) -> None:
        """Publish the longest exposure as a preview when one is due (capture time)."""
        rate = self.options.preview_hz
        if not rate or not captures:
            return
        longest = max(captures, key=lambda c: c.exposure_s)
        now_ns = longest.timestamp_ns
        period_ns = round(1e9 / rate)
        due = self.next_preview_ns
        if due is not None and due - period_ns <= now_ns < due:
            return
        # On the period's grid; after a gap, or a clock that went back, the grid starts here.
        on_grid = due is not None and due <= now_ns < due + period_ns
        self.next_preview_ns = (due if on_grid else now_ns) + period_ns
        try:
            png = preview_png(longest.image, self.step.response.bits)
            self.transport.publish(self.preview_key, png)
        except Exception as exc:  # a viewer's nicety: never the bracket path's problem
            log.warning("preview not published: %s", _one_line(exc))

    def run(self) -> NodeStats:
        rate = self.camera.bracket.rate_hz
        period_ns = round(1e9 / rate) if rate else 0
        next_start_ns: int | None = None
        try:
            self.await_subscriber()
            while not self.stop.is_set():
                limit = self.options.max_brackets
                if limit is not None and self.stats.brackets >= limit:
                    break
                if not self.opened:
                    try:
                        self.source.open()
                        self.source.prepare(self.step.exposures_s)
                    except Exception as exc:
                        self.failed(exc, "retrying")
                        continue
                    self.opened = True
                    if self.stats.state == "retrying":
                        self.stats.state = "ok"
                self.status_due()
                if period_ns:
                    now_ns = self.clock.now_ns()
                    if next_start_ns is None or next_start_ns < now_ns - period_ns:
                        next_start_ns = now_ns
                    if not self.clock.sleep_until(next_start_ns, self.stop):
                        break
                    next_start_ns += period_ns
                try:
                    self.bracket()
                except SourceExhausted as exc:
                    log.info("%s", _one_line(exc))
                    break
                except _BadFrames as bad:
                    self.failed(bad.cause, "failed")
                    continue
                except Exception as exc:
                    if self.stop.is_set():  # the source gave up its wait: a stop, not a fault
                        log.debug("bracket dropped on stop: %s", _one_line(exc))
                        break
                    self.failed(exc, "retrying")
                    continue
                self.failures = 0
                self.backoff_s = self.options.backoff_initial_s
                if self.stats.state != "ok":
                    self.stats.state = "ok"
                    self.publish_status()  # a recovery is news: say it now, not at the next tick
        finally:
            self.close_source()
            self.stats.state = "stopped"
            self.publish_status()
        return self.stats


class _BadFrames(Exception):
    """Frames came but the step cannot use them (wrong size or type, no reference)."""

    def __init__(self, cause: BaseException) -> None:
        super().__init__(str(cause))
        self.cause = cause


def main(
    config: RoomConfig,
    camera_id: str,
    *,
    source: FrameSource,
    transport: Transport,
    clock: Clock | None = None,
    stop_event: threading.Event | None = None,
    options: NodeOptions | None = None,
    step: CameraStep | None = None,
    on_bracket: BracketCallback | None = None,
) -> NodeStats:
    """Run camera ``camera_id`` of ``config`` until ``stop_event`` is set, the source's
    recording ends or ``options.max_brackets`` brackets are published; returns the counters.

    ``clock`` paces brackets (the camera's ``bracket.rate_hz``) and stamps status messages
    (wall time by default; pass the simulated source's clock to run in simulated time). A
    capture that fails once ``stop_event`` is set (a source whose wait for a frame the stop
    cut short) ends the node without counting an error.
    ``step`` defaults to one built from the camera's calibration file (exposure adaptation
    on when the source controls its exposure). ``on_bracket(captures, result)`` is called
    after each published observation (benches, viewers, tests).
    """
    step = step or make_step(config, camera_id, adapt=source.controls_exposure)
    if not source.controls_exposure and step.settings.adapt:
        step.settings = replace(step.settings, adapt=False)
    stop = stop_event or threading.Event()
    node = _Node(
        config,
        camera_id,
        source,
        transport,
        clock or WallClock(stop=stop),
        stop,
        options or NodeOptions(),
        step,
        on_bracket,
    )
    return node.run()


# ----------------------------------------------------------------------------- command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``space camera``."""
    parser.add_argument("--config", type=Path, required=True, help="room configuration TOML")
    parser.add_argument("--camera", required=True, help="camera id in the room configuration")
    parser.add_argument(
        "--simulated-time",
        action="store_true",
        help="sim sources: run in simulated time, as fast as frames render (default: paced "
        "to wall time)",
    )
    parser.add_argument(
        "--max-brackets", type=int, default=None, help="stop after this many brackets"
    )
    parser.add_argument(
        "--preview-hz",
        type=float,
        default=NodeOptions.preview_hz,
        help="preview images per second of capture time for viewers (default %(default)g; 0: none)",
    )
    parser.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING, ERROR")
    add_credentials_argument(parser)


def run(args: argparse.Namespace) -> int:
    """``space camera``: run one camera node until SIGINT/SIGTERM; SpaceError on bad input."""
    setup_logging(args.log_level)
    room = load_room(args.config)
    room.camera(args.camera)
    security = session_security(room, identity("camera", args.camera), args.credentials)
    stop = threading.Event()
    clock: Clock = SimulatedClock() if args.simulated_time else WallClock()
    source = make_source(room, args.camera, clock=clock, stop=stop)
    step = make_step(room, args.camera, adapt=source.controls_exposure)
    options = NodeOptions(max_brackets=args.max_brackets, preview_hz=args.preview_hz)
    with stop_on_signals(stop), open_transport(room.zenoh, security) as transport:
        log.info("camera %s: %s, publishing on %s", args.camera, source.describe(), room.room)
        stats = main(
            room,
            args.camera,
            source=source,
            transport=transport,
            clock=clock,
            stop_event=stop,
            options=options,
            step=step,
        )
    log.info(
        "camera %s stopped: %d brackets, %d frames, %d errors",
        args.camera,
        stats.brackets,
        stats.frames,
        stats.errors,
    )
    return 0


def _cli(argv: list[str] | None = None) -> int:
    from space.runtime import run_module

    return run_module("space camera", "Run one camera node.", add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(_cli())
