"""A secure room's router: the access control generated from the room allows each identity its
own job only (deny by default), and over real processes on loopback (``space bench security``)
no intruder joins, no forged message gets through, and the room's own flows all arrive."""

from __future__ import annotations

import dataclasses

import pytest

from space.acl import permissions, room_acl, room_identities
from space.config import EXAMPLE_ROOM, FolderSource, SecuritySettings, load_room


@pytest.fixture(scope="module")
def room():
    base = load_room(EXAMPLE_ROOM)
    return dataclasses.replace(base, security=SecuritySettings(True, None, ("ros-bridge",)))


def _allowed(acl: dict, ident: str, flow: str, message: str) -> set[str]:
    """The key expressions ``ident`` may ``message`` in ``flow``."""
    policy = next(p for p in acl["policies"] if f"{ident}@demo" in p["subjects"])
    rules = [r for r in acl["rules"] if r["id"] in policy["rules"]]
    return {
        key
        for r in rules
        if r["permission"] == "allow" and flow in r["flows"] and message in r["messages"]
        for key in r["key_exprs"]
    }


def test_everything_is_denied_but_each_identitys_own_job(room) -> None:
    acl = room_acl(room)
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert all(rule["permission"] == "allow" for rule in acl["rules"])
    subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert subjects == {f"{i}@demo": [f"{i}@demo"] for i in room_identities(room) if i != "router"}
    assert len({r["id"] for r in acl["rules"]}) == len(acl["rules"])


def test_a_camera_puts_only_on_its_own_keys(room) -> None:
    acl = room_acl(room)
    assert _allowed(acl, "camera:cam1", "ingress", "put") == {
        "space/demo/cameras/cam1/observations",
        "space/demo/cameras/cam1/status",
        "space/demo/cameras/cam1/preview",
        "space-sim/demo/clock/wait/cam1",
    }
    assert _allowed(acl, "camera:cam1", "ingress", "declare_subscriber") == {
        "space-sim/demo/clock/grant"
    }
    assert _allowed(acl, "camera:cam1", "ingress", "query") == set()
    assert _allowed(acl, "camera:cam1", "ingress", "declare_queryable") == set()


def test_fusion_reads_cameras_and_writes_positions_and_its_status(room) -> None:
    acl = room_acl(room)
    assert _allowed(acl, "fusion", "ingress", "put") == {
        "space/demo/robots/*/position",
        "space/demo/fusion/status",
    }
    assert _allowed(acl, "fusion", "ingress", "declare_subscriber") == {
        "space/demo/cameras/*/observations",
        "space/demo/cameras/*/status",
        "space-sim/demo/clock/grant",
    }
    assert _allowed(acl, "fusion", "ingress", "declare_queryable") == {
        "space/demo/robots/*/position"
    }
    assert _allowed(acl, "fusion", "egress", "query") == {"space/demo/robots/*/position"}


@pytest.mark.parametrize("ident", ["recorder", "client:ros-bridge"])
def test_recorder_and_clients_subscribe_and_query_but_never_put(room, ident: str) -> None:
    acl = room_acl(room)
    assert _allowed(acl, ident, "ingress", "put") == set()
    assert _allowed(acl, ident, "ingress", "declare_queryable") == set()
    assert _allowed(acl, ident, "ingress", "declare_subscriber") >= {"space/**"}
    assert _allowed(acl, ident, "ingress", "query") == {"space/**"}


def test_the_clock_is_for_its_participants_and_only_in_a_simulated_room(room) -> None:
    acl = room_acl(room)
    grant = "space-sim/demo/clock/grant"
    for ident in room_identities(room)[1:]:
        puts = _allowed(acl, ident, "ingress", "put")
        assert (grant in puts) == (ident == "sim")
        hears = _allowed(acl, ident, "egress", "put")
        assert (grant in hears) == (ident.startswith("camera:") or ident in ("fusion", "recorder"))
    real = dataclasses.replace(
        room,
        cameras=tuple(
            dataclasses.replace(c, source=FolderSource(path=room.path)) for c in room.cameras
        ),
    )
    assert "sim" not in room_identities(real)
    assert not any("space-sim" in k for uses in permissions(real).values() for _, ks in uses
                   for k in ks)  # fmt: skip


@pytest.mark.slow
def test_bench_security_refuses_every_attack_and_carries_every_flow() -> None:
    from space.apps.bench.security import format_security_bench, run_security_bench

    result = run_security_bench(attempts=2, latency_s=3.0)
    assert result["sessions_joined"] == 0, result["sessions"]
    assert result["messages_delivered"] == 0, result["messages"]
    assert set(result["sessions"]) == {
        "plain_tcp",
        "tls_without_client_certificate",
        "tls_certificate_of_another_ca",
        "tls_expired_certificate",
    }
    assert all(v["attempts"] == 2 for v in result["messages"].values())
    assert len(result["messages"]) >= 12
    assert result["legitimate_all_delivered"], result["legitimate"]
    # every refused TLS handshake is logged
    assert result["router_refusals_logged"] >= 6, result["router_refusal_example"]
    tcp, tls = result["latency"]["tcp"], result["latency"]["tls"]
    for leg in (tcp, tls):
        assert leg["exit_code"] == 0, leg
        assert leg["p50_ms"] is not None and leg["received"]["samples"] > 50, leg
        assert leg["rmse_multi_m"] is not None and leg["rmse_multi_m"] < 0.005, leg
    # The same observations through the same node: security changes no position (the order
    # in which two cameras' observations of one instant arrive may vary a little).
    assert tls["rmse_multi_m"] == pytest.approx(tcp["rmse_multi_m"], abs=0.0005)
    assert "tls_expired_certificate" in format_security_bench(result)


@pytest.mark.slow
def test_the_secure_demo_gives_the_same_positions_as_the_plain_one(
    room_calibration, tmp_path_factory: pytest.TempPathFactory
) -> None:
    from demo_support import leftovers, reference_run, run_demo_process

    calibration = room_calibration.path.parent / "calibration"
    plain = reference_run(tmp_path_factory, calibration)
    out = tmp_path_factory.mktemp("demo-secure")
    run = run_demo_process(calibration, out, "--secure")
    assert run.returncode == 0, run.stderr[-3000:]
    summary, before = run.summary, plain.summary
    assert summary["notes"] == [
        "secure: mutual TLS only, the router's access control for 5 identities (keys made "
        "for this run only)"
    ]
    # The same observations heard, but for a camera's first or last few, which can go out
    # before the demo's own listener is known to its session or after the listener stopped.
    assert summary["observations"].keys() == before["observations"].keys()
    for camera, count in before["observations"].items():
        heard = summary["observations"][camera]
        assert abs(heard - count) <= max(2, 0.03 * count), summary["observations"]
    alpha, alpha_before = summary["robots"]["alpha"], before["robots"]["alpha"]
    assert alpha["identity_bound"] and alpha["misidentified"] == 0
    assert alpha["samples"] == pytest.approx(alpha_before["samples"], abs=5)
    # The fused figures vary a little from run to run (which camera's bracket of an instant
    # reaches the fusion node first), with or without security: millimetres, not more.
    assert alpha["rmse_m"] == pytest.approx(alpha_before["rmse_m"], abs=0.003)
    router_log = (out / "logs" / "router.log").read_text()
    assert "listening on tls/127.0.0.1:" in router_log and "mutual TLS only" in router_log
    assert "recorded" in (out / "logs" / "recorder.log").read_text()
    assert not leftovers(run.marker)


def test_a_federated_rooms_router_brings_its_own_rooms_keys_only(room) -> None:
    room = dataclasses.replace(
        room, security=dataclasses.replace(room.security, federated_rooms=("lab2",))
    )
    acl = room_acl(room)
    policy = next(p for p in acl["policies"] if p["subjects"] == ["router@lab2"])
    rules = [r for r in acl["rules"] if r["id"] in policy["rules"]]
    puts = {k for r in rules if "ingress" in r["flows"] and "put" in r["messages"]
            for k in r["key_exprs"]}  # fmt: skip
    assert puts == {"space/lab2/**"}
    assert not any("space-sim" in k for r in rules for k in r["key_exprs"])


def _federated_room(root, room_id: str, port: int, peer: str, peer_port: int | None):
    from space.apps.keys import router_hosts
    from space.config import ZenohSettings, dump_room
    from space.credentials import init_folder

    folder = root / room_id
    folder.mkdir()
    endpoint = f"tls/127.0.0.1:{port}"
    peers = (f"tls/127.0.0.1:{peer_port}",) if peer_port else ()
    room = dataclasses.replace(
        load_room(EXAMPLE_ROOM),
        room=room_id,
        zenoh=ZenohSettings(mode="client", connect=(endpoint,), connect_timeout_s=5.0),
        router=ZenohSettings(mode="router", listen=(endpoint,), connect=peers),
        security=SecuritySettings(True, folder / "keys", ("viewer",), (peer,)),
    )
    room = load_room(dump_room(room, folder / "room.toml"))
    idents = [(i, router_hosts(room) if i == "router" else ()) for i in room_identities(room)]
    init_folder(folder / "keys", room_id, idents)
    return room


def test_federated_rooms_routers_link_over_tls_and_carry_each_rooms_own_keys(tmp_path) -> None:
    import time

    from space.processes import free_port
    from space.security import session_security
    from space.transport import open_transport

    port_a, port_b = free_port(), free_port()
    a = _federated_room(tmp_path, "demo", port_a, "lab2", None)
    b = _federated_room(tmp_path, "lab2", port_b, "demo", port_a)
    ca_a, ca_b = (r.security.credentials / "ca.pem" for r in (a, b))
    first, second = ca_a.read_bytes(), ca_b.read_bytes()
    ca_a.write_bytes(first + second)  # each router trusts the other room's CA too
    ca_b.write_bytes(second + first)

    def session(room, ident, settings=None):
        return open_transport(settings or room.zenoh, session_security(room, ident))

    heard_b, heard_a = [], []
    with session(a, "router", a.router), session(b, "router", b.router):
        with (
            session(a, "fusion") as fusion_a,
            session(b, "camera:cam0") as camera_b,
            session(b, "client:viewer") as viewer_b,
            session(a, "client:viewer") as viewer_a,
        ):
            viewer_b.subscribe("space/*/robots/*/position", lambda k, p: heard_b.append((k, p)))
            viewer_a.subscribe("space/**", lambda k, p: heard_a.append((k, p)))
            lab2 = ("space/lab2/cameras/cam0/observations", b"lab2")
            deadline = time.monotonic() + 30
            while not (heard_b and lab2 in heard_a) and time.monotonic() < deadline:
                fusion_a.publish("space/demo/robots/alpha/position", b"demo")
                camera_b.publish("space/demo/robots/alpha/position", b"forged")
                camera_b.publish("space/lab2/cameras/cam0/observations", b"lab2")
                time.sleep(0.1)
            time.sleep(0.3)
    assert ("space/demo/robots/alpha/position", b"demo") in heard_b
    assert ("space/lab2/cameras/cam0/observations", b"lab2") in heard_a
    assert all(payload != b"forged" for _, payload in heard_a + heard_b)


def test_a_program_reads_a_secure_rooms_positions_as_its_client(tmp_path) -> None:
    import time

    from space.client import latest_positions, subscribe_positions
    from space.errors import ConfigError
    from space.messages import Position, encode
    from space.processes import free_port
    from space.security import session_security
    from space.transport import open_transport

    room = _federated_room(tmp_path, "demo", free_port(), "lab2", None)
    with pytest.raises(ConfigError, match="name the client whose credentials to use"):
        subscribe_positions(room.path)
    covariance = ((1e-6, 0.0, 0.0), (0.0, 1e-6, 0.0), (0.0, 0.0, 1e-6))
    position = Position(room="demo", robot="alpha", track=1, timestamp_ns=time.time_ns(),
                        position_m=(1.0, 2.0, 0.3), covariance_m2=covariance,
                        velocity_m_s=(0.0, 0.0, 0.0), cameras=("cam0", "cam1"),
                        identity_bound=True)  # fmt: skip
    payload = encode(position)
    with (
        open_transport(room.router, session_security(room, "router")),
        open_transport(room.zenoh, session_security(room, "fusion")) as fusion,
        subscribe_positions(room.path, "alpha", client="viewer") as stream,
    ):
        fusion.declare_queryable(
            "space/demo/robots/*/position",
            lambda s: [("space/demo/robots/alpha/position", payload)],
        )
        deadline = time.monotonic() + 10
        got = None
        while got is None and time.monotonic() < deadline:
            fusion.publish("space/demo/robots/alpha/position", payload)
            got = stream.get(timeout_s=0.2)
        assert got is not None and got.robot == "alpha"
        latest = latest_positions(room.path, client="viewer", timeout_s=2.0)
        assert list(latest) == ["alpha"]
