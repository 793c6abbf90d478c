"""Room configuration: the shipped example, every kind of mistake, paths, trajectories, writing."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import tomllib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from space.config import (
    CircleTrajectory,
    Figure8Trajectory,
    FolderSource,
    LineTrajectory,
    OpenCVSource,
    PylonSource,
    SimSource,
    WaypointsTrajectory,
    ZenohSettings,
    dump_room,
    load_room,
)
from space.errors import ConfigError

EXAMPLE = Path(__file__).resolve().parents[1] / "deploy" / "room.example.toml"


def example_data() -> dict:
    return tomllib.loads(EXAMPLE.read_text(encoding="utf-8"))


def write(tmp_path: Path, data: dict, name: str = "room.toml") -> Path:
    path = tmp_path / name
    path.write_text(tomli_w.dumps(data), encoding="utf-8")
    return path


def load_error(tmp_path: Path, data: dict) -> str:
    path = write(tmp_path, data)
    with pytest.raises(ConfigError) as info:
        load_room(path)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(str(path.resolve()) + ": ")
    return message


# ----------------------------------------------------------------------------- the example


def test_example_loads_with_the_demo_room() -> None:
    room = load_room(EXAMPLE)
    assert room.room == "demo"
    assert room.size_m == (6.0, 5.0, 3.0)
    assert room.camera_ids == ("cam0", "cam1", "cam2", "cam3")
    assert len(room.robots) == 3
    assert room.zenoh.mode == "client" and not room.zenoh.multicast_scouting
    assert room.router.mode == "router" and room.router.listen == room.zenoh.connect


def test_example_cameras_are_high_in_the_corners_looking_at_the_floor_centre() -> None:
    room = load_room(EXAMPLE)
    seeds = set()
    for cam in room.cameras:
        src = cam.source
        assert isinstance(src, SimSource) and src.profile == "room"
        x, y, z = src.position_m
        assert 2.6 <= z <= 3.0
        assert min(x, 6 - x) < 0.5 and min(y, 5 - y) < 0.5, "in a corner"
        assert src.look_at_m == pytest.approx((3.0, 2.5, 0.0))
        assert cam.calibration == EXAMPLE.parent / "calibration" / f"{cam.id}.toml"
        assert cam.bracket.reference_exposure_s == 0.002
        assert cam.bracket.exposures_s == (0.009, 0.010, 0.011)
        seeds.add(src.seed)
    assert len(seeds) == 4


def test_example_robots_cover_the_floor_and_two_pass_within_10_cm_every_lap() -> None:
    room = load_room(EXAMPLE)
    codes = [r.identity_code for r in room.robots]
    assert len(set(codes)) == 3 and {len(c) for c in codes} == {8}
    for robot in room.robots:
        assert 0.1 <= robot.ired_height_m <= 0.5
    times_s = np.arange(0.0, 120.0, 0.005)
    tracks = {r.id: r.position_m(times_s) for r in room.robots}
    xy = np.concatenate([p[:, :2] for p in tracks.values()])
    # together they reach every 1 m cell of the floor's inner 5 × 4 m
    cells = {(int(x), int(y)) for x, y in xy}
    assert {(i, j) for i in range(1, 5) for j in range(1, 4)} <= cells
    # the closest pair comes within 10 cm in every 20 s window (each of their laps)
    closest = []
    for a, b in itertools.combinations(tracks, 2):
        gap_m = np.linalg.norm(tracks[a] - tracks[b], axis=1)
        closest.append((gap_m.reshape(6, -1).min(axis=1).max(), a, b))
    worst_lap_m, a, b = min(closest)
    assert worst_lap_m < 0.10, (a, b, worst_lap_m)
    assert worst_lap_m > 0.02, "IREDs must not coincide"


def test_example_is_commented_for_users() -> None:
    text = EXAMPLE.read_text(encoding="utf-8")
    comments = [line for line in text.splitlines() if line.lstrip().startswith("#")]
    assert len(comments) >= 30
    for kind in ("sim", "folder", "opencv", "pylon", "circle", "line", "figure8", "waypoints"):
        assert kind in text


# ----------------------------------------------------------------------------- mistakes


def _parent(data: dict, path: str) -> tuple[dict, str]:
    """The table holding a dotted path of the document (digits index arrays) and its last key."""
    *parents, last = path.split(".")
    for part in parents:
        data = data[int(part)] if part.isdigit() else data[part]
    return data, last


def _set(path: str, value: object) -> Callable[[dict], None]:
    """A mutation of the example document: set (or, with DELETE, remove) a dotted path."""

    def mutate(data: dict) -> None:
        node, last = _parent(data, path)
        if value is DELETE:
            del node[last]
        else:
            node[last] = value

    return mutate


def _rename(path: str, new_name: str) -> Callable[[dict], None]:
    def mutate(data: dict) -> None:
        node, last = _parent(data, path)
        node[new_name] = node.pop(last)

    return mutate


DELETE = object()
MISTAKES = {
    "typo in a key": (
        _rename("cameras.2.bracket.exposures_s", "exposure_s"),
        "cameras[2].bracket.exposure_s: unknown key; did you mean 'exposures_s'?",
    ),
    "typo at the top level": (
        _rename("robots", "robot"),
        "robot: unknown key; did you mean 'robots'?",
    ),
    "typo in a source": (
        _set("cameras.1.source.sead", 5),
        "cameras[1].source.sead: unknown key; did you mean 'seed'?",
    ),
    "wrong type": (
        _set("robots.1.current_ma", "five"),
        "robots[1].current_ma: expected a number, got string 'five'",
    ),
    "wrong type in an array": (
        _set("cameras.3.bracket.exposures_s", [0.009, "ten", 0.011]),
        "cameras[3].bracket.exposures_s[1]: expected a number",
    ),
    "missing field": (
        _set("cameras.0.source.seed", DELETE),
        "cameras[0].source.seed: missing required field",
    ),
    "missing room id": (_set("room.id", DELETE), "room.id: missing required field"),
    "duplicate camera id": (
        _set("cameras.2.id", "cam0"),
        "cameras[2].id: duplicate camera id 'cam0' (also cameras[0])",
    ),
    "duplicate robot id": (
        _set("robots.1.id", "alpha"),
        "robots[1].id: duplicate robot id 'alpha'",
    ),
    "reserved track name": (_set("robots.1.id", "track-1"), "robots[1].id: 'track-1'"),
    "codes of unequal length": (
        _set("robots.2.identity_code", "1101110"),
        "robots[2].identity_code: '1101110' has 7 bits but robot 'alpha' has 8",
    ),
    "same code twice": (
        _set("robots.2.identity_code", "10101111"),
        "robots[2].identity_code: robots 'alpha' and 'charlie' both have the code '10101111'",
    ),
    "code not binary": (_set("robots.2.identity_code", "1101x101"), "0s and 1s"),
    "code never changes level": (_set("robots.2.identity_code", "00000000"), "never changes"),
    "exposure not longer than the reference": (
        _set("cameras.0.bracket.exposures_s", [0.009, 0.001]),
        "cameras[0].bracket.exposures_s[1]: 0.001 s must be longer than",
    ),
    "bracket rate too high": (
        _set("cameras.0.bracket.rate_hz", 40.0),
        "cameras[0].bracket.rate_hz: 40 Hz leaves 25.0 ms per bracket",
    ),
    "bracket rate without room for the readouts": (
        _set("cameras.1.bracket.rate_hz", 20.0),
        "cameras[1].bracket.rate_hz: 20 Hz leaves 50.0 ms per bracket but its 4 frames take "
        "72.0 ms (exposures 32.0 ms + 4 readouts of 10.0 ms); at most 13.8 Hz",
    ),
    "sim camera outside the room": (
        _set("cameras.1.source.position_m", [6.5, 0.2, 2.8]),
        "cameras[1].source.position_m: x = 6.5 m is outside the room",
    ),
    "trajectory leaves the floor": (
        _set("robots.0.trajectory.radius_m", 2.8),
        "robots[0].trajectory: leaves the floor",
    ),
    "infinite number": (
        _set("robots.0.current_ma", math.inf),
        "robots[0].current_ma: must be finite",
    ),
    "negative current": (
        _set("robots.0.current_ma", -1.0),
        "robots[0].current_ma: must be positive",
    ),
    "real-time priority out of range": (
        _set("fusion.realtime_priority", 120),
        "fusion.realtime_priority: must be 0 (normal scheduling) to 99, got 120",
    ),
    "unknown source kind": (
        _set("cameras.0.source.kind", "webcam"),
        "cameras[0].source.kind: 'webcam' is not one of sim, folder, opencv, pylon",
    ),
}


@pytest.mark.parametrize("mistake", list(MISTAKES))
def test_each_mistake_is_one_line_naming_file_and_field(tmp_path: Path, mistake: str) -> None:
    mutate, expected = MISTAKES[mistake]
    data = example_data()
    mutate(data)
    assert expected in load_error(tmp_path, data)


@pytest.mark.parametrize(
    "endpoint",
    ["127.0.0.1:7447", "tcp/127.0.0.1", "tcp/127.0.0.1:99999", "tcp/127.0.0.1:0", "bogus/x:1"],
)
def test_bad_endpoint(tmp_path: Path, endpoint: str) -> None:
    data = example_data()
    data["zenoh"]["connect"] = ["tcp/127.0.0.1:7447", endpoint]
    message = load_error(tmp_path, data)
    assert f"zenoh.connect[1]: {endpoint!r}" in message


def test_good_endpoints(tmp_path: Path) -> None:
    data = example_data()
    data["zenoh"]["connect"] = ["tcp/[::1]:7447", "udp/localhost:7000", "tcp/10.0.0.2:7447#x=1"]
    data["zenoh"]["router"]["listen"] = ["tcp/127.0.0.1:0", "unixsock-stream/tmp/z.sock"]
    room = load_room(write(tmp_path, data))
    assert room.zenoh.connect[0] == "tcp/[::1]:7447"


def test_zenoh_mode_checks(tmp_path: Path) -> None:
    data = example_data()
    data["zenoh"]["mode"] = "broker"
    assert "zenoh.mode: 'broker' is not one of peer, client, router" in load_error(tmp_path, data)
    data["zenoh"] = {"mode": "client"}
    assert "zenoh.connect: a client needs at least one connect endpoint" in load_error(
        tmp_path, data
    )
    data["zenoh"] = {"mode": "peer"}
    assert "zenoh.listen: a peer without listen or connect" in load_error(tmp_path, data)
    data["zenoh"] = {"mode": "peer", "listen": ["tcp/127.0.0.1:7500"], "router": {"mode": "x"}}
    assert "zenoh.router.mode: unknown key" in load_error(tmp_path, data)


def test_router_listen_defaults_to_where_nodes_connect(tmp_path: Path) -> None:
    data = example_data()
    data["zenoh"] = {"mode": "client", "connect": ["tcp/127.0.0.1:7600"], "gossip": True}
    room = load_room(write(tmp_path, data))
    assert room.router.listen == ("tcp/127.0.0.1:7600",)
    assert room.router.mode == "router" and room.zenoh.gossip


def test_an_empty_bracket_table_gives_the_papers_cycle(tmp_path: Path) -> None:
    data = example_data()
    data["cameras"][0]["bracket"] = {}
    room = load_room(write(tmp_path, data))
    assert room.cameras[0].bracket.exposures_s == (0.009, 0.010, 0.011)
    assert room.cameras[0].bracket.reference_exposure_s == 0.002
    assert room.cameras[0].bracket.rate_hz is None


def test_unreadable_and_invalid_toml(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"nope\.toml: cannot read"):
        load_room(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[room\nid = 1\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"bad\.toml: invalid TOML"):
        load_room(bad)


def test_unknown_ids_name_the_known_ones() -> None:
    room = load_room(EXAMPLE)
    assert room.camera("cam2").id == "cam2"
    assert room.robot("bravo").current_ma == 5.0
    with pytest.raises(ConfigError, match=r"no camera 'cam9' \(known: cam0, cam1, cam2, cam3\)"):
        room.camera("cam9")
    with pytest.raises(ConfigError, match=r"no robot 'delta' \(known: alpha, bravo, charlie\)"):
        room.robot("delta")


# ----------------------------------------------------------------------------- sources, paths


def test_every_source_kind_and_relative_paths(tmp_path: Path) -> None:
    data = example_data()
    data["cameras"][0]["source"] = {"kind": "folder", "path": "captures/cam0", "loop": True}
    data["cameras"][1]["source"] = {"kind": "opencv", "device": 2}
    data["cameras"][2]["source"] = {"kind": "pylon", "serial": "40012345"}
    data["cameras"][3]["source"] = {"kind": "pylon", "emulation": True}
    data["cameras"][3]["calibration"] = "../shared/cam3.toml"
    del data["cameras"][2]["calibration"]
    (tmp_path / "site").mkdir()
    room = load_room(write(tmp_path / "site", data))
    base = (tmp_path / "site").resolve()
    assert room.cameras[0].source == FolderSource(path=base / "captures" / "cam0", loop=True)
    assert room.cameras[1].source == OpenCVSource(device=2)
    assert room.cameras[2].source == PylonSource(serial="40012345")
    assert room.cameras[3].source == PylonSource(serial=None, emulation=True)
    assert room.cameras[2].calibration == base / "calibration" / "cam2.toml"
    assert room.cameras[3].calibration == tmp_path.resolve() / "shared" / "cam3.toml"


def test_bracket_rates_count_the_readouts_a_source_is_known_to_take(tmp_path: Path) -> None:
    """The simulated room cameras read out in 10 ms a frame: 13.8 brackets/s of the paper's
    cycle at most; a real camera's readout is not in the config, so only its exposures count."""
    data = example_data()
    data["cameras"][0]["bracket"]["rate_hz"] = 13.8
    data["cameras"][1]["bracket"]["rate_hz"] = 25.0
    data["cameras"][1]["source"] = {"kind": "opencv", "device": 2}
    room = load_room(write(tmp_path, data))
    assert [c.bracket.rate_hz for c in room.cameras[:2]] == [13.8, 25.0]
    data["cameras"][0]["bracket"]["rate_hz"] = 14.0
    assert "at most 13.8 Hz" in load_error(tmp_path, data)
    data["cameras"][0]["bracket"]["rate_hz"] = 13.8
    data["cameras"][1]["bracket"]["rate_hz"] = 32.0
    assert load_error(tmp_path, data).endswith(
        "cameras[1].bracket.rate_hz: 32 Hz leaves 31.2 ms per bracket but its exposures take "
        "32.0 ms; at most 31.2 Hz"
    )


def test_dump_then_load_gives_the_same_room(tmp_path: Path) -> None:
    room = load_room(EXAMPLE)
    smaller = dataclasses.replace(room, cameras=room.cameras[:2], robots=room.robots[1:])
    path = dump_room(smaller, tmp_path / "derived.toml")
    again = load_room(path)
    assert again == dataclasses.replace(smaller, path=path.resolve())


# ----------------------------------------------------------------------------- trajectories


def test_trajectories_follow_their_documented_shapes() -> None:
    circle = CircleTrajectory(centre_m=(3.0, 2.5), radius_m=1.0, period_s=8.0)
    t = np.array([0.0, 2.0, 4.0, 8.0])
    np.testing.assert_allclose(circle.xy_m(t), [[4, 2.5], [3, 3.5], [2, 2.5], [4, 2.5]], atol=1e-12)
    cw = dataclasses.replace(circle, clockwise=True)
    np.testing.assert_allclose(cw.xy_m(2.0), [3.0, 1.5], atol=1e-12)

    line = LineTrajectory(start_m=(1.0, 1.0), end_m=(3.0, 1.0), period_s=10.0)
    np.testing.assert_allclose(line.xy_m(np.array([0.0, 2.5, 5.0, 10.0]))[:, 0], [1, 2, 3, 1])

    eight = Figure8Trajectory(centre_m=(3.0, 2.5), half_size_m=(2.0, 1.0), period_s=4.0)
    np.testing.assert_allclose(
        eight.xy_m(np.array([0.0, 1.0, 2.0])), [[3, 2.5], [5, 2.5], [3, 2.5]], atol=1e-12
    )
    np.testing.assert_allclose(eight.xy_m(0.5), [3 + 2 * math.sqrt(0.5), 3.5], atol=1e-12)


def test_waypoints_move_at_constant_speed() -> None:
    square = WaypointsTrajectory(points_m=((1, 1), (3, 1), (3, 2)), speed_m_s=0.5, closed=True)
    length_m = 2 + 1 + math.sqrt(5)
    assert square.period_s == pytest.approx(length_m / 0.5)
    t = np.linspace(0, square.period_s, 2001)
    steps = np.linalg.norm(np.diff(square.xy_m(t), axis=0), axis=1)
    np.testing.assert_allclose(steps.sum(), length_m, rtol=1e-3)
    np.testing.assert_allclose(square.xy_m(6.0), [3.0, 2.0], atol=1e-12)
    open_path = dataclasses.replace(square, closed=False)
    assert open_path.period_s == pytest.approx(2 * 3 / 0.5)
    there_and_back = open_path.xy_m(np.array([6.0, 9.0, 12.0]))
    np.testing.assert_allclose(there_and_back, [[3, 2], [2.5, 1], [1, 1]])


def test_robot_position_and_identity_bits() -> None:
    room = load_room(EXAMPLE)
    alpha = room.robot("alpha")
    assert alpha.position_m(np.zeros(4)).shape == (4, 3)
    assert alpha.position_m(1.0)[2] == pytest.approx(0.30)
    cycle_ns = room.fusion.identity_cycle_ns
    bits = "".join("1" if alpha.bit(k * cycle_ns + 1, cycle_ns) else "0" for k in range(16))
    assert bits == alpha.identity_code * 2
    assert all(alpha.ired_on(k * cycle_ns + 1, cycle_ns) for k in range(16))  # level code
    no_path = dataclasses.replace(alpha, trajectory=None)
    with pytest.raises(ConfigError, match="has no trajectory"):
        no_path.position_m(0.0)


def test_reconnect_backoff_is_read_checked_and_written_back(tmp_path: Path) -> None:
    from space.transport import zenoh_config

    room = load_room(EXAMPLE)
    assert (room.zenoh.reconnect_initial_s, room.zenoh.reconnect_max_s) == (0.1, 0.25)
    retry = json.loads(zenoh_config(room.zenoh).get_json("connect/retry"))
    assert retry["period_init_ms"] == 100 and retry["period_max_ms"] == 250
    again = load_room(dump_room(room, tmp_path / "again.toml"))
    assert again.zenoh == room.zenoh
    data = example_data()
    data["zenoh"]["reconnect_max_s"] = 0.05
    assert "zenoh.reconnect_max_s: must be at least reconnect_initial_s" in load_error(
        tmp_path, data
    )
    data["zenoh"]["reconnect_initial_s"] = -1.0
    assert "zenoh.reconnect_initial_s" in load_error(tmp_path, data)
    alone = ZenohSettings(mode="client", connect=("tcp/127.0.0.1:7447",), reconnect_max_s=0.5)
    retry = json.loads(zenoh_config(alone).get_json("connect/retry"))
    assert retry["period_init_ms"] == 500 and retry["period_max_ms"] == 500
    assert (
        json.loads(
            zenoh_config(ZenohSettings(listen=("tcp/127.0.0.1:0",))).get_json("connect/retry")
        )
        is None
    )
