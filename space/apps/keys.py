"""``space keys``: make and show a secure room's credentials and the router's access control.

``space keys init --config ROOM.toml [--out DIR]`` makes the room's certificate authority and a
key and certificate for every identity the room names (:mod:`space.credentials`: the router,
with the addresses nodes reach it at as subject alternative names, each camera, the fusion
node, the recorder, a simulated room's driver and each of ``security.clients``).
``space keys add-client NAME --config ROOM.toml`` issues one more client (add NAME to
``security.clients`` and restart the router so that its access control knows it);
``space keys issue IDENTITY --config ROOM.toml`` issues a new key and certificate for any
identity (a new camera, or a replacement of a lost or expiring one); both take ``--keys DIR``
for a credentials folder other than the room's. ``space keys acl --config ROOM.toml``
prints the access control the router builds from the room (Zenoh's ``access_control`` JSON, for
a router run by hand such as ``zenohd``). Keys are never printed; each file written is named.
"""

from __future__ import annotations

import argparse
import json
import re
from collections.abc import Sequence
from pathlib import Path

from space.acl import room_acl, room_identities
from space.config import RoomConfig, load_room
from space.credentials import CA_CERT, NODE_DAYS, ROLES, add_node, identity, init_folder
from space.errors import SpaceError
from space.security import credentials_folder

_SUFFIX = re.compile(r"[?#].*")


def endpoint_host(endpoint: str) -> str | None:
    """The host of a Zenoh endpoint (``tls/10.0.0.2:7447`` -> ``10.0.0.2``), None without one."""
    core = _SUFFIX.sub("", endpoint)
    _, slash, rest = core.partition("/")
    host, colon, _ = rest.rpartition(":")
    return host.strip("[]") if slash and colon and host else None


def router_hosts(room: RoomConfig, extra: Sequence[str] = ()) -> list[str]:
    """The names the router's certificate answers to: where it listens, where the nodes
    connect, and ``extra``."""
    endpoints = [*room.router.listen, *room.zenoh.connect]
    hosts = [h for h in map(endpoint_host, endpoints) if h]
    return list(dict.fromkeys([*hosts, *extra]))


def _parse_identity(text: str) -> str:
    role, _, name = text.partition(":")
    return identity(role, name or None)


def _init(args: argparse.Namespace) -> int:
    room = load_room(args.config)
    out = Path(args.out) if args.out else credentials_folder(room)
    hosts = router_hosts(room, args.host)
    idents = [(i, hosts if i == "router" else ()) for i in room_identities(room)]
    written = init_folder(out, room.room, idents, force=args.force, days=_days(args.days))
    print(f"room {room.room}: CA {out / CA_CERT} (its key ca.key stays with whoever issues keys)")
    for files in written:
        print(f"  {files.identity}: {files.key.name} (0600), {files.certificate.name}")
    print(f"router certificate answers to {', '.join(hosts) or 'no address (add --host)'}")
    return 0


def _issue(args: argparse.Namespace, ident: str) -> int:
    room = load_room(args.config)
    folder = Path(args.keys) if args.keys else credentials_folder(room)
    hosts = router_hosts(room, args.host) if ident == "router" else args.host
    files = add_node(folder, room.room, ident, hosts, _days(args.days))
    print(f"{ident}: {files.key} (0600), {files.certificate}")
    return 0


def _add_client(args: argparse.Namespace) -> int:
    ident = identity("client", args.name)
    _issue(args, ident)
    print(f"add {args.name!r} to [security] clients in the room config and restart the router")
    return 0


def _issue_any(args: argparse.Namespace) -> int:
    return _issue(args, _parse_identity(args.identity))


def _acl(args: argparse.Namespace) -> int:
    print(json.dumps(room_acl(load_room(args.config)), indent=2))
    return 0


def _days(days: int) -> int:
    if days < 1:
        raise SpaceError(f"--days {days}: at least 1")
    return days


def _days_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--days", type=int, default=NODE_DAYS,
                   help=f"how long the certificates are valid (default {NODE_DAYS}); a link "
                   "closes when its certificate expires")  # fmt: skip


def _issuing_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, required=True, help="room configuration TOML")
    p.add_argument("--keys", type=Path, default=None,
                   help="credentials folder with the CA (default: the room's)")  # fmt: skip
    _days_argument(p)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The subcommands of ``space keys``."""
    sub = parser.add_subparsers(dest="keys_command", required=True, metavar="WHAT")
    p = sub.add_parser("init", help="a room CA and a key and certificate per node")
    p.add_argument("--config", type=Path, required=True, help="room configuration TOML")
    p.add_argument("--out", type=Path, default=None,
                   help="credentials folder (default: security.credentials, or keys/ beside "
                   "the room file)")  # fmt: skip
    p.add_argument("--host", action="append", default=[], metavar="NAME",
                   help="another address or DNS name of the router (repeatable)")  # fmt: skip
    p.add_argument("--force", action="store_true", help="replace an existing CA (and all keys)")
    _days_argument(p)
    p.set_defaults(keys_run=_init)
    p = sub.add_parser("add-client", help="a key and certificate for client:NAME")
    p.add_argument("name", help="the client's name, e.g. ros-bridge")
    _issuing_arguments(p)
    p.set_defaults(keys_run=_add_client, host=())
    p = sub.add_parser("issue", help="a new key and certificate for one identity")
    p.add_argument("identity", help=f"e.g. camera:cam0, fusion ({', '.join(ROLES)})")
    _issuing_arguments(p)
    p.add_argument("--host", action="append", default=[], metavar="NAME",
                   help="router: an address or DNS name it answers to (repeatable)")  # fmt: skip
    p.set_defaults(keys_run=_issue_any)
    p = sub.add_parser("acl", help="print the router's access control for a room (JSON)")
    p.add_argument("--config", type=Path, required=True, help="room configuration TOML")
    p.set_defaults(keys_run=_acl)


def run(args: argparse.Namespace) -> int:
    """``space keys WHAT``."""
    try:
        return int(args.keys_run(args))
    except FileExistsError as exc:
        raise SpaceError(f"{exc.filename}: already exists") from None
