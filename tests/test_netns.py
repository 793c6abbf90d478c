"""The room spread over hosts: network namespaces stand in for machines.

Each camera node runs in a namespace of its own, the router in another, the fusion node in a
third, the demo's conductor and the recorder in a fourth; they are joined by veth pairs to a
bridge in a switch namespace, on 10.201.0.0/24, an address range that exists only inside these
namespaces. Loopback stays down in every one of them, so nothing can talk except over those
addresses. The same observations and positions must come out as on loopback.

Needs root and ``ip netns`` (the tests run as root here and in CI); skipped otherwise.
Namespaces are always removed.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from demo_support import observations_of, reference_run, run_demo_process

SUBNET = "10.201.0"
PORT = 7447


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


class Hosts:
    """Namespaces ``<name> -> address`` on one bridge (in a namespace of its own)."""

    def __init__(self, addresses: dict[str, str]) -> None:
        tag = f"sp{os.getpid() % 100000}"
        self.tag = tag
        self.switch = f"{tag}-sw"
        self.ns = {name: f"{tag}-{name}" for name in addresses}
        self.addresses = addresses
        self.made: list[str] = []

    def _must(self, *args: str) -> None:
        done = _ip(*args)
        if done.returncode:
            raise RuntimeError(f"ip {' '.join(args)}: {done.stderr.strip()}")

    def create(self) -> None:
        for ns in [self.switch, *self.ns.values()]:
            self._must("netns", "add", ns)
            self.made.append(ns)
        self._must("-n", self.switch, "link", "add", "br0", "type", "bridge")
        self._must("-n", self.switch, "link", "set", "br0", "up")
        for index, (name, ns) in enumerate(self.ns.items()):
            port = f"{self.tag}p{index}"
            self._must("link", "add", port, "netns", self.switch, "type", "veth",
                       "peer", "name", "eth0", "netns", ns)  # fmt: skip
            self._must("-n", self.switch, "link", "set", port, "master", "br0", "up")
            self._must("-n", ns, "addr", "add", f"{self.addresses[name]}/24", "dev", "eth0")
            self._must("-n", ns, "link", "set", "eth0", "up")

    def prefix(self, name: str) -> str:
        return f"ip netns exec {self.ns[name]}"

    def remove(self) -> None:
        for ns in reversed(self.made):
            pids = _ip("netns", "pids", ns).stdout.split()
            for pid in pids:
                with contextlib.suppress(ProcessLookupError, ValueError):
                    os.kill(int(pid), 9)
            _ip("netns", "del", ns)
        self.made.clear()


@pytest.fixture
def hosts():
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("network namespaces need root and the ip command (iproute2)")
    if SUBNET + "." in _ip("-o", "addr").stdout:
        pytest.skip(f"{SUBNET}.0/24 is in use on this machine; the test needs it unused")
    made = Hosts({"router": f"{SUBNET}.1", "fusion": f"{SUBNET}.2", "ctl": f"{SUBNET}.3",
                  "cam0": f"{SUBNET}.10", "cam1": f"{SUBNET}.11"})  # fmt: skip
    try:
        made.create()
    except RuntimeError as exc:
        made.remove()
        pytest.skip(f"cannot make network namespaces here: {exc}")
    try:
        yield made
    finally:
        made.remove()
        assert not any(ns in _ip("netns", "list").stdout for ns in made.ns.values())


@pytest.mark.slow
def test_the_room_over_namespaced_hosts_gives_the_positions_it_gives_on_loopback(
    hosts: Hosts, room_calibration, tmp_path_factory: pytest.TempPathFactory
) -> None:
    calibration = room_calibration.path.parent / "calibration"
    reference = reference_run(tmp_path_factory, calibration)
    assert reference.returncode == 0, reference.stderr[-2000:]
    prefixes = []
    for role in ("router", "fusion", "cam0", "cam1"):
        prefixes += ["--exec-prefix", f"{role}={hosts.prefix(role)}"]
    run = run_demo_process(
        calibration, tmp_path_factory.mktemp("demo-netns"),
        "--router-listen", f"tcp/{SUBNET}.1:{PORT}", *prefixes,
        prefix=("ip", "netns", "exec", hosts.ns["ctl"]),
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    assert f"router on tcp/{SUBNET}.1:{PORT}" in run.stderr
    # Nothing but the namespaces' own addresses exists on these hosts (loopback is down).
    assert hosts.ns, "nothing to check"
    for ns in hosts.ns.values():
        shown = _ip("-n", ns, "-o", "addr").stdout
        assert "127.0.0.1" not in shown and shown.count("inet ") == 1
    # The camera nodes did the same work frame for frame (the run ends once every camera has
    # published its brackets up to the end)...
    observations = observations_of(run.rrd)
    assert observations and observations == observations_of(reference.rrd)
    # ... and the fusion node gave the same positions (the last one per robot and capture
    # time: the order in which two cameras' brackets of one instant arrive may differ).
    here = {(p["robot"], p["timestamp_ns"]): p for p in run.position_messages()}
    there = {(p["robot"], p["timestamp_ns"]): p for p in reference.position_messages()}
    assert any(p["identity_bound"] for p in here.values())
    common = set(here) & set(there)
    assert len(common) >= 0.9 * max(len(here), len(there))
    gaps = np.array([math.dist(here[k]["position_m"], there[k]["position_m"]) for k in common])
    assert np.median(gaps) < 5e-4 and gaps.max() < 0.05
    assert run.summary["robots"]["alpha"]["identity_bound"]


@pytest.mark.slow
def test_cleanup_leaves_no_namespace_behind(hosts: Hosts) -> None:
    names = list(hosts.ns.values())
    hosts.remove()
    listed = _ip("netns", "list").stdout
    assert not any(name in listed for name in names)
    assert not Path(f"/run/netns/{hosts.switch}").exists()
