"""What a node of a secure room brings to its Zenoh session: its checked credentials and, for
the router, the access control.

:func:`session_security` is called by every node before it opens its session: with the room's
``[security]`` off it returns None (plain sessions, as before); on, it finds the node's files
(``--credentials DIR``, else ``$CREDENTIALS_DIRECTORY`` where systemd has loaded the unit's
credentials, else ``security.credentials``, else ``keys`` beside the room file),
checks them (:func:`space.credentials.load_node_credentials`: one line naming the file, before
any network traffic) and, for the router, adds the access control generated from the room
(:func:`space.acl.room_acl`). :mod:`space.transport` turns it into Zenoh's TLS settings.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from space.acl import room_acl
from space.config import RoomConfig
from space.credentials import NodeFiles, load_node_credentials, node_files
from space.errors import ConfigError

DEFAULT_FOLDER = "keys"
SYSTEMD_CREDENTIALS = "CREDENTIALS_DIRECTORY"  # where systemd's LoadCredential= puts them


@dataclass(frozen=True)
class SessionSecurity:
    """Mutual TLS for one session: the node's files; ``acl``: the router's access control
    (Zenoh's ``access_control`` object), None for every other node. ``client_certificate``
    False opens a TLS session that shows no certificate of its own (only to check that a
    router refuses it: ``space bench security``)."""

    files: NodeFiles
    acl: dict[str, Any] | None = None
    client_certificate: bool = True


def credentials_folder(room: RoomConfig, override: Path | None = None) -> Path:
    """Where a node of ``room`` finds its credentials (see the module notes)."""
    if override is not None:
        return Path(override)
    if os.environ.get(SYSTEMD_CREDENTIALS):
        return Path(os.environ[SYSTEMD_CREDENTIALS])
    return room.security.credentials or room.path.parent / DEFAULT_FOLDER


def session_security(
    room: RoomConfig, ident: str, credentials: Path | None = None
) -> SessionSecurity | None:
    """The checked security of identity ``ident``'s session, None when the room's security is
    off; CredentialsError (one line naming the file) when its files are not right."""
    if not room.security.enabled:
        if credentials is not None:
            raise ConfigError(f"{room.path}: --credentials given but security.enabled is false")
        return None
    files = load_node_credentials(
        node_files(credentials_folder(room, credentials), ident), room.room
    )
    return SessionSecurity(files, room_acl(room) if ident == "router" else None)


def add_credentials_argument(parser: argparse.ArgumentParser) -> None:
    """The ``--credentials DIR`` option every node takes."""
    parser.add_argument(
        "--credentials",
        type=Path,
        default=None,
        metavar="DIR",
        help="this node's credentials folder (ca.pem, <identity>.key/.pem), instead of the "
        "room's security.credentials; e.g. $CREDENTIALS_DIRECTORY under systemd",
    )


def check_tls_only(endpoints: Sequence[str], what: str) -> None:
    """ConfigError naming ``what`` unless every endpoint is ``tls/`` (security on)."""
    for endpoint in endpoints:
        if not endpoint.startswith("tls/"):
            raise ConfigError(f"{what} {endpoint!r}: not a tls/ endpoint (the room's security "
                              "is on: the router listens on TLS only)")  # fmt: skip
