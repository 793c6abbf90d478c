"""Frame sources: the simulated room, frame-folder replay, OpenCV/V4L2 and pylon (through
pylon's own camera emulation)."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from clock_support import HeldClock
from hypothesis import given
from hypothesis import strategies as st

from space.camera_step import make_step
from space.config import FolderSource, OpenCVSource, PylonSource, ZenohSettings, load_room
from space.frame_step import FrameStep
from space.frames import FrameFolderWriter
from space.messages import Spot
from space.sources import SimulatedClock, SourceError, SourceExhausted, WallClock, make_source
from space.sources.base import check_image
from space.sources.folder import FolderFrameSource
from space.sources.opencv import (
    OpenCVFrameSource,
    exposure_to_v4l2,
    to_grey,
    v4l2_to_exposure,
)
from space.sources.sim import SimFrameSource

ROOM = Path(__file__).resolve().parents[1] / "deploy" / "room.example.toml"
BRACKET_S = (0.002, 0.009, 0.010, 0.011)


@pytest.fixture(scope="module")
def room():
    return load_room(ROOM)


# ----------------------------------------------------------------------------- sim


def test_sim_frames_follow_the_simulated_clock_and_the_robots(room):
    start_ns = 7 * 10**9
    clock = SimulatedClock(start_ns)
    with SimFrameSource(room, "cam0", clock=clock) as source:
        captures = source.capture_bracket(BRACKET_S)
    t_ns = start_ns
    assert captures, "nothing to check"
    for capture, commanded in zip(captures, BRACKET_S, strict=True):
        assert capture.image.shape == (1024, 1280) and capture.image.dtype == np.uint8
        assert capture.exposure_s == pytest.approx(commanded, abs=1e-6)
        assert capture.timestamp_ns == t_ns + round(capture.exposure_s * 5e8)
        t_ns += round((capture.exposure_s + 0.010) * 1e9)  # the room profile reads out in 10 ms
    assert clock.now_ns() == t_ns
    cycle = room.fusion.identity_cycle_ns
    assert captures, "nothing to check"
    for capture in captures:
        truth = capture.truth
        assert truth.robot_ids == room.robot_ids
        for k, robot in enumerate(room.robots):
            expected = robot.position_m(capture.timestamp_ns * 1e-9)
            np.testing.assert_allclose(truth.position_m[k], expected, atol=1e-9)
            assert truth.on[k] == robot.ired_on(capture.timestamp_ns, cycle)
            assert truth.distance_m[k] == pytest.approx(
                np.linalg.norm(expected - np.asarray(room.camera("cam0").source.position_m))
            )
    longest = captures[-1]
    background = float(np.median(longest.image))
    for k in range(len(room.robots)):
        u, v = np.round(longest.truth.pixel_px[k]).astype(int)
        assert longest.truth.in_image[k]
        peak = int(longest.image[v - 2 : v + 3, u - 2 : u + 3].max())
        if longest.truth.on[k]:
            assert peak > background + 40
        else:
            assert peak < background + 15


def test_a_prepared_sim_source_has_every_exposure_s_background_before_its_first_frame(room):
    source = SimFrameSource(room, "cam0", clock=SimulatedClock(10**9))
    with pytest.raises(SourceError, match="prepare before open"):
        source.prepare(BRACKET_S)
    with source:
        source.prepare(BRACKET_S)
        tiles = dict(source._sim._tiles)
        assert len(tiles) == len(BRACKET_S)
        captures = source.capture_bracket(BRACKET_S)
        assert source._sim._tiles.keys() == tiles.keys()  # no frame rendered a tile of its own
    assert [c.exposure_s for c in captures] == pytest.approx(BRACKET_S)


def test_sim_identity_codes_switch_ireds_between_brackets(room):
    """On/off codes: over one code length of brackets every robot is seen off at least once
    and on mostly."""
    room = dataclasses.replace(
        room, robots=tuple(dataclasses.replace(r, identity_levels_ma=None) for r in room.robots)
    )
    cycle = room.fusion.identity_cycle_ns
    clock = SimulatedClock(0)
    seen_on = np.zeros(len(room.robots))
    seen = 0
    with SimFrameSource(room, "cam2", clock=clock) as source:
        for bit in range(len(room.robots[0].identity_code)):
            clock.sleep_until(bit * cycle + cycle // 2)
            truth = source.capture(0.002).truth
            expected = [r.identity_code[bit] == "1" for r in room.robots]
            assert truth.on.tolist() == expected
            seen_on += truth.on
            seen += 1
    assert np.all(seen_on < seen) and np.all(seen_on > seen / 2)


def test_sim_paced_to_wall_time_stamps_frames_now(room):
    before = time.time_ns()
    with SimFrameSource(room, "cam1", clock=WallClock()) as source:
        capture = source.capture(0.002)
    after = time.time_ns()
    assert before < capture.timestamp_ns < after


def test_sim_source_stop_ends_the_wait_for_a_frame(room):
    stop = threading.Event()
    with SimFrameSource(room, "cam0", clock=HeldClock(10**9, hold_s=10.0), stop=stop) as source:
        timer = threading.Timer(0.3, stop.set)
        timer.start()
        start = time.monotonic()
        with pytest.raises(SourceError, match=r"sim camera cam0 .*: stopped while a frame was"):
            source.capture(0.011)
        timer.join()
    assert time.monotonic() - start < 3.0  # the stop, not the clock's 10 s


def test_wall_clock_sleeps_end_when_its_own_stop_is_set():
    stop = threading.Event()
    clock = WallClock(stop=stop)
    assert clock.sleep_until(time.time_ns() + 20_000_000)  # 20 ms, not stopped
    timer = threading.Timer(0.1, stop.set)
    timer.start()
    start = time.monotonic()
    assert not clock.sleep_until(time.time_ns() + 10 * 10**9)
    assert time.monotonic() - start < 2.0
    timer.join()
    assert not WallClock().sleep_until(time.time_ns() + 10**9, stop)  # the sleep's own stop


def test_sim_source_configuration_errors(room):
    with pytest.raises(SourceError, match="sensor is 1280x1024 px, the camera is configured as"):
        cameras = (replace(room.cameras[0], resolution_px=(640, 480)), *room.cameras[1:])
        SimFrameSource(replace(room, cameras=cameras), "cam0").open()
    lost = replace(room, robots=(replace(room.robots[0], trajectory=None), *room.robots[1:]))
    with pytest.raises(SourceError, match="robot 'alpha' has no trajectory"):
        SimFrameSource(lost, "cam0")
    with pytest.raises(SourceError, match="capture before open"):
        SimFrameSource(room, "cam0").capture(0.002)
    with SimFrameSource(room, "cam0", clock=SimulatedClock(0)) as source:
        with pytest.raises(SourceError, match="exposure must be a positive time"):
            source.capture(-0.001)


def test_make_source_builds_each_kind(room, tmp_path):
    assert isinstance(make_source(room, "cam0"), SimFrameSource)
    folder = replace(room.cameras[0], source=FolderSource(path=tmp_path))
    opencv = replace(room.cameras[1], source=OpenCVSource(device=3))
    pylon = replace(room.cameras[2], source=PylonSource(serial="123", emulation=True))
    other = replace(room, cameras=(folder, opencv, pylon))
    assert isinstance(make_source(other, "cam0"), FolderFrameSource)
    assert make_source(other, "cam1").describe() == "opencv camera /dev/video3"
    assert make_source(other, "cam2").describe() == "emulated pylon camera 123"


# ----------------------------------------------------------------------------- folder


@pytest.fixture(scope="module")
def recorded(room):
    """Three simulated brackets of cam0, as captured."""
    with SimFrameSource(room, "cam0", clock=SimulatedClock(10**9)) as source:
        return [source.capture_bracket(BRACKET_S) for _ in range(3)]


def write_folder(path: Path, brackets, *, skip=None, camera="cam0", size=None) -> Path:
    """Captured ``brackets`` as a frame folder; ``skip``: (bracket, exposure) left out;
    ``size``: (W, H) to resize every image to."""
    with FrameFolderWriter(path) as writer:
        for b, captures in enumerate(brackets):
            for c, t in zip(captures, BRACKET_S, strict=True):
                if skip == (b, t):
                    continue
                image = c.image if size is None else cv2.resize(c.image, size)
                writer.add(
                    image,
                    camera=camera,
                    bracket=b,
                    timestamp_ns=c.timestamp_ns,
                    exposure_s=c.exposure_s,
                    current_ma=5.0,
                )
    return path


def test_folder_replays_brackets_as_recorded(recorded, tmp_path):
    source = FolderFrameSource(write_folder(tmp_path, recorded), "cam0", resolution_px=(1280, 1024))
    assert not source.controls_exposure
    with source:
        assert recorded, "nothing to check"
        for captures in recorded:
            # asked in another order: frames come in the order asked
            replayed = source.capture_bracket((0.011, 0.002, 0.010, 0.009))
            assert replayed, "nothing to check"
            for got, want in zip(replayed, [captures[i] for i in (3, 0, 2, 1)], strict=True):
                np.testing.assert_array_equal(got.image, want.image)
                assert got.timestamp_ns == want.timestamp_ns
                assert got.exposure_s == want.exposure_s
                assert got.truth is None
        with pytest.raises(SourceExhausted, match="all 3 brackets read"):
            source.capture_bracket(BRACKET_S)


def test_folder_single_captures_walk_the_brackets_and_loop(recorded, tmp_path):
    write_folder(tmp_path, recorded[:2], camera="recorded")
    with FolderFrameSource(tmp_path, "cam0", loop=True) as source:
        order = []
        for _ in range(3):
            for t in BRACKET_S:
                order.append(source.capture(t).timestamp_ns)
    stamps = [[c.timestamp_ns for c in captures] for captures in recorded[:2]]
    assert order == [*stamps[0], *stamps[1], *stamps[0]]


def test_folder_gaps_and_bad_frames_are_named(recorded, tmp_path):
    gap = write_folder(tmp_path / "gap", recorded, skip=(1, 0.010))
    with FolderFrameSource(gap, "cam0") as source:
        source.capture_bracket(BRACKET_S)
        with pytest.raises(SourceError, match=r"bracket 1 of camera 'cam0' has no frame at 10 ms"):
            source.capture_bracket(BRACKET_S)
        assert len(source.capture_bracket(BRACKET_S)) == 4  # the next bracket is whole
    small = write_folder(tmp_path / "small", recorded[:1], size=(640, 512))
    with FolderFrameSource(small, "cam0", resolution_px=(1280, 1024)) as source:
        with pytest.raises(SourceError, match=r"line 2 .* frame is 640x512 px.*1280x1024"):
            source.capture_bracket(BRACKET_S)
    with pytest.raises(SourceError, match="not a folder"):
        FolderFrameSource(tmp_path / "missing", "cam0").open()


def test_folder_with_several_cameras_needs_the_right_id(tmp_path):
    with FrameFolderWriter(tmp_path) as writer:
        for name in ("a", "b"):
            writer.add(np.zeros((4, 4), np.uint8), camera=name, bracket=0, timestamp_ns=0,
                       exposure_s=0.002, current_ma=5.0)  # fmt: skip
    with pytest.raises(SourceError, match=r"no frames of camera 'c' \(cameras: a, b\)"):
        FolderFrameSource(tmp_path, "c").open()


# ----------------------------------------------------------------------------- opencv


def test_opencv_missing_device_is_one_clear_line():
    source = OpenCVFrameSource(47, resolution_px=(1280, 1024))
    with pytest.raises(SourceError) as info:
        source.open()
    assert (
        str(info.value) == "opencv camera /dev/video47: cannot be opened (no such device, or busy)"
    )
    with pytest.raises(SourceError, match="capture before open"):
        source.capture(0.002)


def test_opencv_source_without_manual_exposure_is_refused(tmp_path):
    """An image sequence opens through the real VideoCapture but has no exposure control."""
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"f{i:03d}.png"), np.full((8, 10), 40 * i, np.uint8))
    source = OpenCVFrameSource(str(tmp_path / "f%03d.png"), backend=cv2.CAP_IMAGES)
    with pytest.raises(SourceError, match="does not accept manual exposure"):
        source.open()


def test_opencv_frames_become_grey():
    bgr = np.zeros((4, 5, 3), np.uint8)
    bgr[..., 2] = 100  # red
    grey = to_grey(bgr)
    assert grey.shape == (4, 5) and int(grey[0, 0]) == round(0.299 * 100)
    assert to_grey(np.ones((4, 5, 1), np.uint16)).shape == (4, 5)
    bgra = np.zeros((4, 5, 4), np.uint8)
    assert to_grey(bgra).shape == (4, 5)
    with pytest.raises(SourceError, match="frame dtype is float64"):
        check_image(to_grey(np.zeros((4, 5))), None, "cam")


@given(st.floats(min_value=1e-4, max_value=1.0))
def test_v4l2_exposure_units_round_trip_to_100_us(exposure_s):
    value = exposure_to_v4l2(exposure_s)
    assert abs(v4l2_to_exposure(value) - exposure_s) <= 50e-6 + 1e-12
    assert exposure_to_v4l2(v4l2_to_exposure(value)) == value


# ----------------------------------------------------------------------------- pylon

PYLON_SCRIPT = r"""
import json, sys
import numpy as np
from space.sources.pylon import PylonFrameSource
from space.sources.base import SourceError
folder, width, height = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
exposures = json.loads(sys.argv[4])
out = {}
try:
    PylonFrameSource("no-such-serial", emulation=True).open()
except SourceError as exc:
    out["missing"] = str(exc)
try:
    PylonFrameSource(emulation=True, resolution_px=(40000, 10)).open()
except SourceError as exc:
    out["too_big"] = str(exc)
source = PylonFrameSource(emulation=True, resolution_px=(width, height), image_folder=folder)
with source:
    out["describe"] = source.describe()
    captures = source.capture_bracket(exposures)
    again = source.capture(exposures[0])
for i, c in enumerate(captures):
    np.save(f"{folder}/../got{i}.npy", c.image)
out["exposures"] = [c.exposure_s for c in captures]
out["timestamps"] = [c.timestamp_ns for c in captures]
out["again"] = again.timestamp_ns
if len(sys.argv) > 5:  # the camera node on the emulated camera, reopened: frames from the first
    from space.camera_step import make_step
    from space.nodes.camera import NodeOptions, main
    from space.config import load_room
    from space.transport import LocalBus
    room = load_room(sys.argv[5])
    bus = LocalBus()
    published = []
    bus.subscribe("space/**", lambda key, payload: published.append(json.loads(payload)))
    grabbed = []
    grab = source.capture

    def recorded(exposure_s):  # every frame the node grabs, bracket or frame by frame
        got = grab(exposure_s)
        grabbed.append(got)
        return got

    source.capture = recorded
    stats = main(room, "cam0", source=source, transport=bus, options=NodeOptions(max_brackets=2),
                 step=make_step(room, "cam0", adapt=False))
    out["observations"] = [m for m in published if m["schema"].startswith("space.observation")]
    out["errors"] = stats.errors
    out["statuses"] = [m for m in published if "last_error" in m]
    out["brackets"] = []
    brackets = [grabbed[i:i + len(exposures)] for i in range(0, len(grabbed), len(exposures))]
    for b, bracket in enumerate(brackets):
        for i, c in enumerate(bracket):
            np.save(f"{folder}/../node{b}-{i}.npy", c.image)
        out["brackets"].append([[c.exposure_s, c.timestamp_ns] for c in bracket])
print(json.dumps(out))
"""


@pytest.mark.slow
def test_pylon_emulated_camera_delivers_rendered_frames_through_the_sdk(room_calibration, tmp_path):
    """The emulated Basler camera serves a rendered bracket from a folder (in file order);
    exposure, software trigger, grab/retrieve and timestamps go through the real SDK, and a
    camera node on it publishes, frame by frame, what the frame step finds in the rendered
    frames."""
    pytest.importorskip("pypylon")
    room = room_calibration
    clock = SimulatedClock(0)
    with SimFrameSource(room, "cam0", clock=clock) as sim:
        rendered = sim.capture_bracket(BRACKET_S)
    folder = tmp_path / "images"
    folder.mkdir()
    for i, c in enumerate(rendered):
        cv2.imwrite(str(folder / f"frame{i:02d}.png"), c.image)
    exposures = [0.002, 0.009, 0.0100004, 0.011]
    before = time.time_ns()
    # A fresh process, so PYLON_CAMEMU is set before pypylon is first imported.
    done = subprocess.run(
        [
            sys.executable,
            "-c",
            PYLON_SCRIPT,
            str(folder),
            "1280",
            "1024",
            str(exposures),
            str(room.path),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    after = time.time_ns()
    assert done.returncode == 0, done.stderr[-2000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert "no-such-serial: not found (found: 0815-0000 (BaslerCamEmu))" in out["missing"]
    assert "40000x10 px is larger than the sensor" in out["too_big"]
    assert out["describe"] == "emulated pylon camera (first found)"
    for i, c in enumerate(rendered):
        np.testing.assert_array_equal(np.load(tmp_path / f"got{i}.npy"), c.image)
    # the exposure reported is the camera's read-back: the emulation keeps whole µs
    assert out["exposures"] == pytest.approx([0.002, 0.009, 0.010, 0.011], abs=1e-12)
    stamps = out["timestamps"]
    assert before < stamps[0] < stamps[1] < stamps[2] < stamps[3] < out["again"] < after
    assert len(out["brackets"]) == 2
    # the example room's cameras publish each frame as it is read out: four messages a bracket
    frames_per_bracket = [len(bracket) for bracket in out["brackets"]]
    assert out["errors"] == 0 and len(out["observations"]) == sum(frames_per_bracket), out[
        "statuses"
    ][-1]["last_error"]
    # Each frame's own time places its centroids, so the frame step is run on the frames and
    # times the node grabbed, bracket after bracket as the node ran it.
    frames = FrameStep(make_step(room, "cam0", adapt=False))
    expected = []
    for b, bracket in enumerate(out["brackets"]):
        images = [np.load(tmp_path / f"node{b}-{i}.npy") for i in range(len(bracket))]
        # the emulation serves the folder in file order, bracket after bracket
        for i, image in enumerate(images):
            np.testing.assert_array_equal(
                image, rendered[(b * len(images) + i) % len(rendered)].image
            )
        sequence, _ = frames.begin()
        for i, (image, (exposure_s, stamp_ns)) in enumerate(zip(images, bracket, strict=True)):
            expected.append(frames.frame(sequence, i, image, exposure_s, stamp_ns).observation)
    seen = ranged = 0
    for published, want in zip(out["observations"], expected, strict=True):
        assert before < published["timestamp_ns"] < after
        assert (published["frame_index"], published["timestamp_ns"]) == (
            want.frame_index,
            want.timestamp_ns,
        )
        spots = [Spot(**spot) for spot in published["spots"]]
        assert len(spots) == len(want.spots)
        for got, spot in zip(spots, want.spots, strict=True):
            assert math.hypot(got.u_px - spot.u_px, got.v_px - spot.v_px) < 1e-6
            if spot.distance_m is None:  # a bearing only: no radiometric distance from this frame
                assert got.distance_m is None
            else:
                assert got.distance_m == pytest.approx(spot.distance_m, rel=1e-9)
                ranged += 1
            assert got.flags == spot.flags
        seen += len(spots)
    assert seen and ranged


@pytest.mark.slow
def test_pylon_without_emulation_finds_no_camera_here():
    pytest.importorskip("pypylon")
    script = (
        "from space.sources.pylon import PylonFrameSource\n"
        "from space.sources.base import SourceError\n"
        "try:\n    PylonFrameSource('40012345').open()\n"
        "except SourceError as exc:\n    print(exc)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYLON_CAMEMU"}
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120, env=env
    )
    assert done.stdout.startswith("pylon camera 40012345: not found"), done.stderr[-2000:]


def test_unused_zenoh_settings_do_not_matter_to_sources(room):
    """Sources never touch the network: a room with a broken Zenoh section still renders."""
    broken = replace(room, zenoh=ZenohSettings(mode="client", connect=("tcp/127.0.0.1:1",)))
    with SimFrameSource(broken, "cam3", clock=SimulatedClock(0)) as source:
        assert source.capture(0.002).image.shape == (1024, 1280)
