"""The router's access control for a secure room, generated from the room config.

Zenoh 1.10's ``access_control`` (on the router) matches each session by the common name of its
TLS certificate (``cert_common_names``), which is the node's identity
(:mod:`space.credentials`). Everything is denied unless a rule allows it; each identity gets
exactly what its job needs:

- ``camera:<id>`` puts on its own ``space/<room>/cameras/<id>/{observations,status,preview}``
  (and learns whether anyone subscribes to them); a simulated camera also asks the room's
  clock for time (puts ``space-sim/<room>/clock/wait/<id>``, hears the grants);
- ``fusion`` subscribes to every camera's observations and status, puts robot positions and
  its status, and answers its positions queryable;
- ``recorder`` and every ``client:<name>`` of ``security.clients`` subscribe to and query
  ``space/**`` (their room, and the rooms federated with it: ``space/*/robots/*/position``
  hears every room), and never put;
- ``sim`` (a simulated room's driver, only when a camera is simulated) grants the clock, puts
  the simulated truth and hears everything (its summary);
- the simulated clock's grants reach the cameras, the fusion node and the recorder only;
- the router of each of ``security.federated_rooms`` brings its own room's keys only and
  takes what its own clients subscribe to or ask for.

Flows are seen from the router: *ingress* is what a node sends to the router, *egress* what the
router sends on to it, so a subscriber needs its ``declare_subscriber`` in and the ``put``\\ s
out, and a publisher its ``put`` in and the subscribers' declarations out (a Zenoh client puts
only while it knows of a matching subscriber). :func:`room_acl` returns the JSON object that
goes under ``access_control`` in the router's Zenoh configuration (``space keys acl`` prints it
for a router run by hand, e.g. ``zenohd``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from space.config import RoomConfig, SimSource
from space.credentials import common_name_of, identity
from space.messages import (
    all_camera_status_key,
    all_clock_waits_key,
    all_observations_key,
    all_positions_key,
    camera_status_key,
    clock_grant_key,
    clock_wait_key,
    fusion_status_key,
    observations_key,
    preview_key,
    room_key,
    truth_key,
)

ALL_ROOMS = "space/**"  # what this router carries: its room's keys and its federated rooms'

# What each kind of use needs, as (flow, messages) pairs (see the module notes).
_USES: dict[str, tuple[tuple[str, tuple[str, ...]], ...]] = {
    "publish": (("ingress", ("put",)),),
    "subscribe": (("ingress", ("declare_subscriber",)), ("egress", ("put",))),
    "answer": (("ingress", ("declare_queryable", "reply")), ("egress", ("query",))),
    "query": (("ingress", ("query",)), ("egress", ("reply", "declare_queryable"))),
}


def is_simulated(room: RoomConfig) -> bool:
    """Whether any camera of ``room`` is simulated (the room then has a clock and a driver)."""
    return any(isinstance(cam.source, SimSource) for cam in room.cameras)


def room_identities(room: RoomConfig) -> list[str]:
    """Every identity of ``room`` that needs credentials, router first."""
    out = ["router", *(identity("camera", c) for c in room.camera_ids), "fusion", "recorder"]
    if is_simulated(room):
        out.append("sim")
    out.extend(identity("client", name) for name in room.security.clients)
    return out


def permissions(room: RoomConfig) -> dict[str, list[tuple[str, tuple[str, ...]]]]:
    """Identity -> [(use, key expressions)]: what each identity of ``room`` may do (uses:
    publish, subscribe, answer, query)."""
    r = room.room
    simulated = is_simulated(room)
    grant = [("subscribe", (clock_grant_key(r),))] if simulated else []
    table: dict[str, list[tuple[str, tuple[str, ...]]]] = {}
    for cam in room.cameras:
        own = (observations_key(r, cam.id), camera_status_key(r, cam.id), preview_key(r, cam.id))
        uses = [("publish", own)]
        if isinstance(cam.source, SimSource):
            uses += [("publish", (clock_wait_key(r, cam.id),)), *grant]
        table[identity("camera", cam.id)] = uses
    positions = all_positions_key(r)
    table["fusion"] = [
        ("subscribe", (all_observations_key(r), all_camera_status_key(r))),
        ("publish", (positions, fusion_status_key(r))),
        ("answer", (positions,)),
        *grant,
    ]
    reader = [("subscribe", (ALL_ROOMS,)), ("query", (ALL_ROOMS,))]
    table["recorder"] = [*reader, *grant]
    if simulated:
        table["sim"] = [
            ("publish", (clock_grant_key(r), truth_key(r))),
            ("subscribe", (all_clock_waits_key(r), room_key(r))),
        ]
    for name in room.security.clients:
        table[identity("client", name)] = list(reader)
    return table


# A Zenoh 1.10 client sends a put only while it knows of a matching subscriber (the router
# tells it by forwarding subscriber declarations), and the ACL passes a declaration only to a
# rule whose key expressions include the declared one: so every publisher hears of every
# subscription (``**``; what others subscribe to, never what they publish).
_PUBLISHER_HEARS = {"permission": "allow", "flows": ["egress"],
                    "messages": ["declare_subscriber"], "key_exprs": ["**"]}  # fmt: skip


def _rules(ident: str, uses: Sequence[tuple[str, tuple[str, ...]]]) -> list[dict[str, Any]]:
    rules = []
    if any(use == "publish" for use, _ in uses):
        rules.append({"id": f"{ident} hears subscriptions", **_PUBLISHER_HEARS})
    for index, (use, keys) in enumerate(uses):
        for flow, messages in _USES[use]:
            rules.append({
                "id": f"{ident} {use} {index} {flow}",
                "permission": "allow",
                "flows": [flow],
                "messages": list(messages),
                "key_exprs": list(keys),
            })  # fmt: skip
    return rules


def federated_permissions(room: RoomConfig) -> dict[str, list[tuple[str, tuple[str, ...]]]]:
    """Certificate CN -> uses of each federated room's router: it brings its own room's keys
    (publishes and answers ``space/<peer>/**``) and takes what its clients subscribe to or
    ask for (``space/**``); the simulated clock never crosses rooms."""
    return {
        common_name_of("router", peer): [
            ("publish", (f"space/{peer}/**",)),
            ("answer", (f"space/{peer}/**",)),
            ("subscribe", ("space/**",)),
            ("query", ("space/**",)),
        ]
        for peer in room.security.federated_rooms
    }


def room_acl(room: RoomConfig) -> dict[str, Any]:
    """The router's ``access_control`` object for ``room`` (deny by default; see the notes).
    Subjects are certificate CNs, ``<identity>@<room>``."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    local = {common_name_of(i, room.room): uses for i, uses in permissions(room).items()}
    for cn, uses in {**local, **federated_permissions(room)}.items():
        own = _rules(cn, uses)
        rules.extend(own)
        subjects.append({"id": cn, "cert_common_names": [cn]})
        policies.append({"id": cn, "rules": [rule["id"] for rule in own], "subjects": [cn]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }
