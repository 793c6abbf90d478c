"""A room's credentials: its certificate authority, one key and certificate per node, checked.

Every process of a secure room proves who it is with an X.509 certificate signed by the room's
own certificate authority (CA), and the router lets each identity do only its job
(:mod:`space.acl`). A node's *identity* is one of

    router               the room's Zenoh router
    camera:<id>          a camera node (``camera:cam0``)
    fusion               the fusion node
    recorder             the recorder
    sim                  a simulated room's driver (its clock and its simulated truth)
    client:<name>        a program that reads positions (a ROS bridge, a user's script)

and its certificate's common name (CN) is the identity at its room, ``<identity>@<room>``
(``camera:cam0@demo``), so that rooms sharing a CA, or federated routers trusting each other's
CA, never take one room's node for another's.

Files in a credentials folder follow one naming rule: ``ca.pem`` (the CA's certificate, which
every node needs), ``ca.key`` (the CA's private key: only ``space keys`` needs it, keep it off
the nodes' hosts), and per identity ``<file>.key`` and ``<file>.pem`` where ``<file>`` is the
identity with ``:`` written as ``-`` (``camera-cam0.key``, ``client-ros-bridge.pem``).

Keys are ECDSA P-256, written PKCS#8 PEM with mode 0600 (created so, never widened); a node
refuses a key that its group or others can read. :func:`load_node_credentials` checks, before
any network traffic, everything a node's files can have wrong: missing, unreadable, malformed,
a key that is not the certificate's, a certificate naming another identity, not yet valid or
expired, or not signed by the room's CA; each as a :class:`CredentialsError` of one line
naming the file. The checks use the ``cryptography`` package only (no ASN.1 by hand, no
``openssl`` process).
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import re
import stat
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from space.errors import SpaceError

CA_CERT = "ca.pem"
CA_KEY = "ca.key"
KEY_MODE = 0o600
CA_DAYS = 3650
NODE_DAYS = 825
ROLES = ("router", "camera", "fusion", "recorder", "sim", "client")
_NAMED_ROLES = ("camera", "client")  # roles whose identity carries a name
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}")


class CredentialsError(SpaceError):
    """A key or certificate is missing, unreadable, malformed or not the one needed."""


# ----------------------------------------------------------------------------- identities


def identity(role: str, name: str | None = None) -> str:
    """The identity (certificate CN) of ``role`` (``camera``/``client`` need ``name``)."""
    if role not in ROLES:
        raise CredentialsError(f"unknown role {role!r} (known: {', '.join(ROLES)})")
    if role in _NAMED_ROLES:
        if not name or not _NAME.fullmatch(name):
            raise CredentialsError(
                f"{role} name {name!r}: letters, digits, '_', '.', '-', at most 64 characters"
            )
        return f"{role}:{name}"
    return role


def common_name_of(ident: str, room: str) -> str:
    """The certificate CN of identity ``ident`` in room ``room``: ``fusion@demo``."""
    return f"{ident}@{room}"


def file_stem(ident: str) -> str:
    """The file name (without ``.key``/``.pem``) of identity ``ident``: ``camera:cam0`` ->
    ``camera-cam0``."""
    return ident.replace(":", "-")


@dataclass(frozen=True)
class NodeFiles:
    """Where one node's credentials are: the CA certificate, its key and its certificate."""

    identity: str
    ca: Path
    key: Path
    certificate: Path


def node_files(folder: Path, ident: str) -> NodeFiles:
    """The files of identity ``ident`` in credentials folder ``folder`` (the naming rule)."""
    folder = Path(folder)
    stem = file_stem(ident)
    return NodeFiles(ident, folder / CA_CERT, folder / f"{stem}.key", folder / f"{stem}.pem")


# ----------------------------------------------------------------------------- making


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _write_private(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    """``key`` as PKCS#8 PEM at ``path``, created with mode 0600 (an old file is replaced)."""
    data = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, KEY_MODE)
    with os.fdopen(fd, "wb") as out:
        out.write(data)


def _write_cert(path: Path, cert: x509.Certificate) -> None:
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _subject_alt_names(hosts: Iterable[str]) -> list[x509.GeneralName]:
    names: list[x509.GeneralName] = []
    for host in dict.fromkeys(hosts):
        try:
            address = ipaddress.ip_address(host.strip("[]"))
        except ValueError:
            names.append(x509.DNSName(host))
        else:
            if not address.is_unspecified:
                names.append(x509.IPAddress(address))
    return names


def make_ca(
    room: str, *, days: int = CA_DAYS
) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A new certificate authority for room ``room``: its private key and self-signed
    certificate (CN ``space room <room> CA``, valid ``days`` days)."""
    key = _key()
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"space room {room} CA")])
    now = _now()
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=False,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def issue(
    ca_key: ec.EllipticCurvePrivateKey,
    ca_cert: x509.Certificate,
    cn: str,
    *,
    hosts: Sequence[str] = (),
    days: int = NODE_DAYS,
    not_before: dt.datetime | None = None,
) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A new key and a certificate with common name ``cn`` signed by the CA, usable as TLS
    server and client; ``hosts``: addresses or DNS names it answers on (subject alternative
    names; ``0.0.0.0`` and ``[::]`` are left out). ``not_before``: the start of its validity
    (default now), ``days`` its length."""
    key = _key()
    start = not_before or _now() - dt.timedelta(minutes=5)
    builder = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(start + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
            ),
            critical=False,
        )
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False
        )
    )
    sans = _subject_alt_names(hosts)
    if sans:
        builder = builder.add_extension(x509.SubjectAlternativeName(sans), critical=False)
    return key, builder.sign(ca_key, hashes.SHA256())


def write_node(folder: Path, ident: str, key: ec.EllipticCurvePrivateKey,
               cert: x509.Certificate) -> NodeFiles:  # fmt: skip
    """Write a node's key (0600) and certificate into ``folder`` by the naming rule."""
    files = node_files(folder, ident)
    _write_private(files.key, key)
    _write_cert(files.certificate, cert)
    return files


def init_folder(folder: Path, room: str, identities: Sequence[tuple[str, Sequence[str]]],
                *, force: bool = False, days: int = NODE_DAYS) -> list[NodeFiles]:  # fmt: skip
    """Make a new CA in ``folder`` (created 0700) and a key and certificate, valid ``days``
    days, for each ``(identity, hosts)``. An existing CA is never overwritten unless ``force``
    (a new CA shuts out every certificate of the old one)."""
    folder = Path(folder)
    if (folder / CA_KEY).exists() and not force:
        raise CredentialsError(
            f"{folder / CA_KEY}: a room CA is already there (--force makes a new one, and every "
            "node then needs its new files)"
        )
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    ca_key, ca_cert = make_ca(room)
    _write_private(folder / CA_KEY, ca_key)
    _write_cert(folder / CA_CERT, ca_cert)
    return [
        write_node(
            folder,
            ident,
            *issue(ca_key, ca_cert, common_name_of(ident, room), hosts=hosts, days=days),
        )
        for ident, hosts in identities
    ]


def load_ca(folder: Path) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """The CA's key and certificate from ``folder`` (for issuing more certificates)."""
    folder = Path(folder)
    key = _read_private(folder / CA_KEY)
    cert = _read_cert(folder / CA_CERT)
    _check_pair(folder / CA_KEY, key, cert)
    return key, cert


def add_node(folder: Path, room: str, ident: str, hosts: Sequence[str] = (),
             days: int = NODE_DAYS) -> NodeFiles:  # fmt: skip
    """A new key and certificate for ``ident`` of room ``room`` signed by the CA in ``folder``
    (a new node, or a replacement for a lost or expiring one; the old certificate stays valid
    until it expires or the CA is replaced)."""
    ca_key, ca_cert = load_ca(folder)
    cn = common_name_of(ident, room)
    return write_node(folder, ident, *issue(ca_key, ca_cert, cn, hosts=hosts, days=days))


# ----------------------------------------------------------------------------- checking


def _read(path: Path) -> bytes:
    try:
        return Path(path).read_bytes()
    except FileNotFoundError:
        raise CredentialsError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise CredentialsError(f"{path}: is a folder, not a file") from None
    except OSError as exc:
        raise CredentialsError(f"{path}: cannot read: {exc.strerror or exc}") from None


def check_key_mode(path: Path) -> None:
    """CredentialsError unless only the owner may read the key file at ``path``."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise CredentialsError(f"{path}: no such file") from None
    except OSError as exc:
        raise CredentialsError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise CredentialsError(
            f"{path}: private key readable by others (mode {stat.S_IMODE(mode):04o}); "
            f"chmod 600 {path}"
        )


def _read_private(path: Path) -> ec.EllipticCurvePrivateKey:
    check_key_mode(path)
    data = _read(path)
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except TypeError:
        raise CredentialsError(
            f"{path}: private key is encrypted (a node needs it plain)"
        ) from None
    except ValueError as exc:
        raise CredentialsError(f"{path}: not a PEM private key ({_first_line(exc)})") from None
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise CredentialsError(f"{path}: not an EC private key ({type(key).__name__})")
    return key


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0].rstrip(".") if text else type(exc).__name__


def _read_cert(path: Path) -> x509.Certificate:
    return _read_certs(path)[0]


def _read_certs(path: Path) -> list[x509.Certificate]:
    """Every certificate of a PEM file (a CA file may hold several: federated rooms')."""
    data = _read(path)
    try:
        certs = x509.load_pem_x509_certificates(data)
    except ValueError as exc:
        raise CredentialsError(f"{path}: not a PEM certificate ({_first_line(exc)})") from None
    return certs


def common_name(cert: x509.Certificate) -> str | None:
    """The certificate's subject CN, None if it has none."""
    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(names[0].value) if names else None


def _check_pair(key_path: Path, key: ec.EllipticCurvePrivateKey, cert: x509.Certificate) -> None:
    public = key.public_key().public_bytes(
        serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
    )
    in_cert = cert.public_key().public_bytes(
        serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
    )
    if public != in_cert:
        raise CredentialsError(f"{key_path}: this key is not the one of its certificate")


def _check_dates(path: Path, cert: x509.Certificate, now: dt.datetime) -> None:
    if now < cert.not_valid_before_utc:
        raise CredentialsError(
            f"{path}: certificate not valid before {cert.not_valid_before_utc:%Y-%m-%d %H:%M} UTC"
        )
    if now > cert.not_valid_after_utc:
        raise CredentialsError(
            f"{path}: certificate expired on {cert.not_valid_after_utc:%Y-%m-%d %H:%M} UTC"
        )


def _signed_by_one(cert: x509.Certificate, cas: Sequence[x509.Certificate]) -> bool:
    for ca in cas:
        try:
            cert.verify_directly_issued_by(ca)
        except (ValueError, TypeError, InvalidSignature):
            continue
        return True
    return False


def load_node_credentials(
    files: NodeFiles, room: str, *, now: dt.datetime | None = None
) -> NodeFiles:
    """Check ``files`` for the node of room ``room`` whose identity is ``files.identity`` (see
    the module notes); ``files`` back, or CredentialsError naming the file and what is
    wrong."""
    now = now or _now()
    cas = _read_certs(files.ca)
    for ca in cas:
        _check_dates(files.ca, ca, now)
    key = _read_private(files.key)
    cert = _read_cert(files.certificate)
    _check_pair(files.key, key, cert)
    cn, wanted = common_name(cert), common_name_of(files.identity, room)
    if cn != wanted:
        raise CredentialsError(f"{files.certificate}: certificate is for {cn!r}, not {wanted!r}")
    _check_dates(files.certificate, cert, now)
    if not _signed_by_one(cert, cas):
        raise CredentialsError(
            f"{files.certificate}: certificate not signed by the room CA {files.ca} (issued "
            f"by {cert.issuer.rfc4514_string() or 'no one'})"
        )
    return files
