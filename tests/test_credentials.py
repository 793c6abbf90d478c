"""A secure room's credentials: ``space keys`` makes a CA and a key and certificate per node
(mode 0600, CN = identity), and every way a node's files can be wrong is refused in one line
naming the file, exit status 2, before the node sends anything."""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import os
import re
import shutil
import socket
import stat
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import ExtensionOID

from space.acl import room_identities
from space.apps import cli
from space.config import EXAMPLE_ROOM, SecuritySettings, ZenohSettings, dump_room, load_room
from space.credentials import (
    CredentialsError,
    add_node,
    common_name,
    identity,
    init_folder,
    issue,
    load_ca,
    load_node_credentials,
    node_files,
    write_node,
)
from space.errors import ConfigError


@pytest.fixture()
def listener() -> socket.socket:
    """A TCP port that counts as the router: nothing may connect to it."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen(8)
    sock.setblocking(False)
    yield sock
    sock.close()


def secure_room(tmp_path: Path, port: int, clients: tuple[str, ...] = ("viewer",)):
    endpoint = f"tls/127.0.0.1:{port}"
    room = dataclasses.replace(
        load_room(EXAMPLE_ROOM),
        zenoh=ZenohSettings(mode="client", connect=(endpoint,), connect_timeout_s=0.5),
        router=ZenohSettings(mode="router", listen=(endpoint,)),
        security=SecuritySettings(enabled=True, clients=clients),
    )
    return load_room(dump_room(room, tmp_path / "room.toml"))


@pytest.fixture()
def room(tmp_path: Path, listener: socket.socket):
    room = secure_room(tmp_path, listener.getsockname()[1])
    assert cli.main(["keys", "init", "--config", str(room.path)]) == 0
    return room


def keys(room) -> Path:
    return room.path.parent / "keys"


def no_connection(sock: socket.socket) -> bool:
    try:
        sock.accept()[0].close()
    except BlockingIOError:
        return True
    return False


# ----------------------------------------------------------------------------- making


def test_init_makes_a_ca_and_one_key_and_certificate_per_identity(room, capsys) -> None:
    out = capsys.readouterr().out
    assert "BEGIN" not in out  # keys are never printed
    idents = room_identities(room)
    assert idents == ["router", "camera:cam0", "camera:cam1", "camera:cam2", "camera:cam3",
                      "fusion", "recorder", "sim", "client:viewer"]  # fmt: skip
    folder = keys(room)
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    assert stat.S_IMODE((folder / "ca.key").stat().st_mode) == 0o600
    for ident in idents:
        files = load_node_credentials(node_files(folder, ident), room.room)
        assert stat.S_IMODE(files.key.stat().st_mode) == 0o600
        cert = x509.load_pem_x509_certificate(files.certificate.read_bytes())
        assert common_name(cert) == f"{ident}@demo"
    router = x509.load_pem_x509_certificate((folder / "router.pem").read_bytes())
    sans = router.extensions.get_extension_for_oid(ExtensionOID.SUBJECT_ALTERNATIVE_NAME).value
    assert [str(ip) for ip in sans.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
    assert (folder / "camera-cam0.key").read_text().startswith("-----BEGIN PRIVATE KEY-----")


def test_init_never_replaces_a_ca_unless_forced(room, capsys) -> None:
    before = (keys(room) / "ca.pem").read_bytes()
    assert cli.main(["keys", "init", "--config", str(room.path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "ca.key: a room CA is already there" in err
    assert (keys(room) / "ca.pem").read_bytes() == before
    assert cli.main(["keys", "init", "--config", str(room.path), "--force"]) == 0
    assert (keys(room) / "ca.pem").read_bytes() != before


def test_add_client_and_issue_sign_with_the_room_ca(room, capsys) -> None:
    folder = keys(room)
    assert cli.main(["keys", "add-client", "ros-bridge", "--config", str(room.path)]) == 0
    assert "security] clients" in capsys.readouterr().out
    load_node_credentials(node_files(folder, "client:ros-bridge"), "demo")
    old = (folder / "camera-cam0.pem").read_bytes()
    assert cli.main(["keys", "issue", "camera:cam0", "--config", str(room.path),
                     "--keys", str(folder)]) == 0  # fmt: skip
    assert (folder / "camera-cam0.pem").read_bytes() != old
    load_node_credentials(node_files(folder, "camera:cam0"), "demo")
    assert cli.main(["keys", "issue", "wizard", "--config", str(room.path)]) == 2
    assert "unknown role 'wizard'" in capsys.readouterr().err


def test_keys_acl_prints_the_routers_access_control(room, capsys) -> None:
    assert cli.main(["keys", "acl", "--config", str(room.path)]) == 0
    acl = json.loads(capsys.readouterr().out)
    assert acl["default_permission"] == "deny"
    assert {s["id"] for s in acl["subjects"]} == {
        f"{i}@demo" for i in room_identities(room) if i != "router"
    }


# ----------------------------------------------------------------------------- refusing


def _cam(room):
    return node_files(keys(room), "camera:cam0")


def _copy_from(room, ident: str) -> None:
    """cam0's files replaced by ``ident``'s (a valid pair, for another identity)."""
    files, other = _cam(room), node_files(keys(room), ident)
    shutil.copyfile(other.certificate, files.certificate)
    shutil.copyfile(other.key, files.key)


def _other_ca(room) -> None:
    other = init_folder(room.path.parent / "other", room.room, [("camera:cam0", ())])[0]
    shutil.copyfile(other.certificate, _cam(room).certificate)
    shutil.copyfile(other.key, _cam(room).key)


def _dated(room, start: dt.datetime, days: int) -> None:
    ca_key, ca_cert = load_ca(keys(room))
    key, cert = issue(ca_key, ca_cert, "camera:cam0@demo", not_before=start, days=days)
    write_node(keys(room), "camera:cam0", key, cert)


def _encrypted(room) -> None:
    path = _cam(room).key
    key = serialization.load_pem_private_key(path.read_bytes(), None)
    data = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.BestAvailableEncryption(b"secret"))  # fmt: skip
    path.write_bytes(data)


NOW = dt.datetime.now(dt.UTC)
BREAKAGES = {
    "missing key": (lambda r: _cam(r).key.unlink(), "key", "no such file"),
    "missing certificate": (lambda r: _cam(r).certificate.unlink(), "certificate", "no such file"),
    "missing CA": (lambda r: _cam(r).ca.unlink(), "ca", "no such file"),
    "unreadable key": (
        lambda r: (_cam(r).key.unlink(), _cam(r).key.mkdir(mode=0o700)), "key", "is a folder"
    ),
    "malformed key": (
        lambda r: _cam(r).key.write_text("not a key\n"), "key", "not a PEM private key"
    ),
    "malformed certificate": (
        lambda r: _cam(r).certificate.write_text("-----BEGIN CERTIFICATE-----\nAAAA\n"),
        "certificate", "not a PEM certificate",
    ),
    "malformed CA": (lambda r: _cam(r).ca.write_bytes(b"\x00\x01"), "ca", "not a PEM certificate"),
    "key of another certificate": (
        lambda r: shutil.copyfile(node_files(keys(r), "camera:cam1").key, _cam(r).key),
        "key", "this key is not the one of its certificate",
    ),
    "another identity's certificate": (
        lambda r: _copy_from(r, "camera:cam1"), "certificate",
        "certificate is for 'camera:cam1@demo', not 'camera:cam0@demo'",
    ),
    "wrong role": (
        lambda r: _copy_from(r, "client:viewer"), "certificate",
        "certificate is for 'client:viewer@demo', not 'camera:cam0@demo'",
    ),
    "expired": (lambda r: _dated(r, NOW - dt.timedelta(days=30), 2), "certificate", "expired on"),
    "not yet valid": (
        lambda r: _dated(r, NOW + dt.timedelta(days=3), 30), "certificate", "not valid before"
    ),
    "another CA": (_other_ca, "certificate", "not signed by the room CA"),
    "key readable by others": (
        lambda r: _cam(r).key.chmod(0o644), "key", "private key readable by others (mode 0644)"
    ),
    "encrypted key": (_encrypted, "key", "private key is encrypted"),
}  # fmt: skip


@pytest.mark.parametrize("case", list(BREAKAGES))
def test_a_node_refuses_bad_credentials_in_one_line_before_any_traffic(
    case: str, room, listener: socket.socket, capsys
) -> None:
    breakage, which, what = BREAKAGES[case]
    breakage(room)
    path = {"key": _cam(room).key, "certificate": _cam(room).certificate, "ca": _cam(room).ca}
    code = cli.main(["camera", "--config", str(room.path), "--camera", "cam0", "--log-level",
                     "ERROR"])  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert err.count("\n") == 0, err
    assert err.startswith(f"space camera: {path[which]}: "), err
    assert what in err, err
    assert no_connection(listener)
    with pytest.raises(CredentialsError, match="^" + re.escape(str(path[which]))):
        load_node_credentials(_cam(room), "demo")


def test_the_router_and_the_fusion_node_check_their_own_identity(room, capsys) -> None:
    shutil.copyfile(keys(room) / "recorder.pem", keys(room) / "fusion.pem")
    shutil.copyfile(keys(room) / "recorder.key", keys(room) / "fusion.key")
    assert cli.main(["fusion", "--config", str(room.path)]) == 2
    assert (
        "fusion.pem: certificate is for 'recorder@demo', not 'fusion@demo'"
        in capsys.readouterr().err
    )
    (keys(room) / "router.key").chmod(0o640)
    assert cli.main(["router", "--config", str(room.path)]) == 2
    assert "router.key: private key readable by others (mode 0640)" in capsys.readouterr().err


def test_credentials_dir_overrides_the_rooms_folder(room, tmp_path: Path, capsys) -> None:
    elsewhere = tmp_path / "cam0-credentials"
    elsewhere.mkdir()
    for name in ("ca.pem", "camera-cam0.key", "camera-cam0.pem"):
        shutil.copy2(keys(room) / name, elsewhere / name)
    shutil.rmtree(keys(room))
    code = cli.main(["camera", "--config", str(room.path), "--camera", "cam0",
                     "--credentials", str(tmp_path / "nowhere")])  # fmt: skip
    assert code == 2
    assert f"{tmp_path / 'nowhere' / 'ca.pem'}: no such file" in capsys.readouterr().err
    from space.security import session_security

    security = session_security(room, "camera:cam0", elsewhere)
    assert security is not None and security.files.key == elsewhere / "camera-cam0.key"
    assert security.acl is None


def test_add_node_needs_the_ca_key(room) -> None:
    (keys(room) / "ca.key").unlink()
    with pytest.raises(CredentialsError, match=r"ca\.key: no such file"):
        add_node(keys(room), "demo", identity("client", "late"))


# ----------------------------------------------------------------------------- config


def test_security_is_off_by_default_and_round_trips(tmp_path: Path, listener) -> None:
    assert load_room(EXAMPLE_ROOM).security == SecuritySettings()
    room = secure_room(tmp_path, listener.getsockname()[1], clients=("a", "b"))
    assert room.security == SecuritySettings(True, None, ("a", "b"))
    assert room.security.federated_rooms == ()
    again = load_room(dump_room(room, tmp_path / "again.toml"))
    assert again.security == room.security


@pytest.mark.parametrize(
    ("section", "message"),
    [
        (
            "enabled = true",
            "zenoh.connect[0]: 'tcp/127.0.0.1:7447' is not a tls/ endpoint (security.enabled "
            "is true)",
        ),
        ("enable = true", "security.enable: unknown key; did you mean 'enabled'?"),
        ('clients = ["a", "a"]', "security.clients[1]: duplicate client 'a'"),
        ('clients = ["no spaces"]', "security.clients[0]: 'no spaces' is not a valid id"),
    ],
)
def test_security_section_mistakes_are_one_line(tmp_path: Path, section: str, message: str) -> None:
    text = EXAMPLE_ROOM.read_text() + f"\n[security]\n{section}\n"
    path = tmp_path / "room.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_room(path)
    assert str(info.value).startswith(f"{path.resolve()}: {message}")


def test_credentials_given_to_a_room_without_security_is_an_error(tmp_path, capsys) -> None:
    path = tmp_path / "room.toml"
    path.write_text(EXAMPLE_ROOM.read_text())
    code = cli.main(["fusion", "--config", str(path), "--credentials", str(tmp_path)])
    assert code == 2
    assert "--credentials given but security.enabled is false" in capsys.readouterr().err


def test_router_listen_option_must_be_tls_in_a_secure_room(room, capsys) -> None:
    assert cli.main(["router", "--config", str(room.path), "--listen", "tcp/127.0.0.1:1"]) == 2
    assert "--listen 'tcp/127.0.0.1:1': not a tls/ endpoint" in capsys.readouterr().err


def test_keys_are_created_owner_only_even_with_a_permissive_umask(tmp_path: Path) -> None:
    old = os.umask(0)
    try:
        files = init_folder(tmp_path / "k", "demo", [("fusion", ())])[0]
    finally:
        os.umask(old)
    assert stat.S_IMODE(files.key.stat().st_mode) == 0o600
    assert stat.S_IMODE((tmp_path / "k" / "ca.key").stat().st_mode) == 0o600


def test_the_systemd_drop_ins_load_the_files_the_naming_rule_names() -> None:
    units = Path(__file__).resolve().parents[1] / "deploy" / "systemd" / "secure"
    expected = {
        "space-router.service.d": "router",
        "space-camera@.service.d": "camera-%i",
        "space-fusion.service.d": "fusion",
        "space-recorder.service.d": "recorder",
    }
    assert {p.name for p in units.iterdir()} == set(expected)
    for unit, stem in expected.items():
        lines = (units / unit / "credentials.conf").read_text().splitlines()
        loaded = sorted(
            line.split("=", 1)[1] for line in lines if line.startswith("LoadCredential=")
        )
        assert loaded == sorted(
            f"{name}:/etc/space/keys/{name}" for name in ("ca.pem", f"{stem}.key", f"{stem}.pem")
        )
    assert node_files(Path("/x"), identity("camera", "cam0")).key.name == "camera-cam0.key"


def test_days_sets_how_long_certificates_are_valid(room) -> None:
    assert cli.main(["keys", "issue", "fusion", "--config", str(room.path), "--days", "2"]) == 0
    cert = x509.load_pem_x509_certificate((keys(room) / "fusion.pem").read_bytes())
    assert cert.not_valid_after_utc - cert.not_valid_before_utc == dt.timedelta(days=2)
