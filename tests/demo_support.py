"""Helpers for the tests that run ``space demo`` as a process (test_demo, test_netns).

``demo_command`` builds the command line; ``reference_run`` runs the small loopback demo that
several tests look at, once per test session; ``leftovers`` finds processes still carrying a
run's environment marker (every node inherits the demo's environment). While a demo runs, the
scheduling of every thread of its processes is read from ``/proc`` every half second
(``DemoRun.threads``); ``thread_scheduling`` reads one process's.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from space.realtime import use_realtime_priority

ROOT = Path(__file__).resolve().parents[1]
MARKER = "SPACE_DEMO_TEST_RUN"
# The small room the process tests run: two cameras, one robot, long enough for its identity
# to be bound (about 1.7 s of room time) and a few seconds of identified positions after.
SMALL = ("--cameras", "2", "--robots", "1", "--seconds", "3.5")


@dataclass
class ProcessThreads:
    """A process's command line and its threads' scheduling as last seen: tid -> (name,
    policy, priority), the policy an ``os.SCHED_*`` constant."""

    cmdline: str
    threads: dict[int, tuple[str, int, int]]


def realtime_permitted(priority: int = 10) -> bool:
    """Whether this process may run a thread under SCHED_FIFO at ``priority`` (asked on a
    thread of its own, which then ends)."""
    answer: list[str | None] = []
    thread = threading.Thread(target=lambda: answer.append(use_realtime_priority(priority)))
    thread.start()
    thread.join()
    return answer == [None]


def without_realtime() -> tuple[str, ...] | None:
    """A launcher under which SCHED_FIFO is not permitted: () where it is not anyway,
    ``setpriv`` taking CAP_SYS_NICE away where the RTPRIO limit is 0; None if neither."""
    if not realtime_permitted():
        return ()
    if shutil.which("setpriv") and resource.getrlimit(resource.RLIMIT_RTPRIO)[0] == 0:
        return ("setpriv", "--inh-caps=-sys_nice", "--bounding-set=-sys_nice")
    return None


def thread_scheduling(pid: int) -> dict[int, tuple[str, int, int]]:
    """Every thread of process ``pid``: tid -> (name, policy, priority); {} once it is gone."""
    out = {}
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:
        return out
    for task in tasks:
        try:
            tid = int(task.name)
            name = (task / "comm").read_text().strip()
            out[tid] = (name, os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority)
        except OSError:
            continue
    return out


def _watch_threads(marker: str, proc: subprocess.Popen, seen: dict[int, ProcessThreads]) -> None:
    while proc.poll() is None:
        for pid, cmdline in marked(marker):
            threads = thread_scheduling(pid)
            if threads:
                entry = seen.setdefault(pid, ProcessThreads(cmdline, {}))
                entry.cmdline = cmdline  # a launcher's becomes the node's once it execs
                entry.threads.update(threads)
        time.sleep(0.5)


@dataclass
class DemoRun:
    returncode: int
    stdout: str
    stderr: str
    rrd: Path
    positions: Path
    marker: str
    threads: dict[int, ProcessThreads] = field(default_factory=dict)  # by pid

    @property
    def summary(self) -> dict:
        return json.loads(self.stdout)

    def position_messages(self) -> list[dict]:
        return [json.loads(line) for line in self.positions.read_text().splitlines()]


def demo_command(calibration_dir: Path, out: Path, *extra: str) -> list[str]:
    return [
        sys.executable, "-m", "space.apps.demo", *SMALL, "--json",
        "--calibration-dir", str(calibration_dir), "--rrd", str(out / "demo.rrd"),
        "--positions-out", str(out / "positions.jsonl"), "--log-dir", str(out / "logs"), *extra,
    ]  # fmt: skip


def marked_env() -> tuple[dict[str, str], str]:
    marker = uuid.uuid4().hex
    return {**os.environ, MARKER: marker, "PYTHONUNBUFFERED": "1"}, marker


def run_demo_process(
    calibration_dir: Path, out: Path, *extra: str, prefix: tuple[str, ...] = (), timeout_s=240
) -> DemoRun:
    out.mkdir(parents=True, exist_ok=True)
    env, marker = marked_env()
    proc = subprocess.Popen(
        [*prefix, *demo_command(calibration_dir, out, *extra)], cwd=ROOT, env=env,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    seen: dict[int, ProcessThreads] = {}
    watcher = threading.Thread(target=_watch_threads, args=(marker, proc, seen), daemon=True)
    watcher.start()
    try:
        stdout, stderr = proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        watcher.join()
    return DemoRun(proc.returncode, stdout, stderr, out / "demo.rrd", out / "positions.jsonl",
                   marker, seen)  # fmt: skip


_REFERENCE: dict[str, DemoRun] = {}


def reference_run(tmp_path_factory: pytest.TempPathFactory, calibration_dir: Path) -> DemoRun:
    """The small demo on loopback, run once per session."""
    if "run" not in _REFERENCE:
        out = tmp_path_factory.mktemp("demo-loopback")
        _REFERENCE["run"] = run_demo_process(calibration_dir, out)
    return _REFERENCE["run"]


def marked(marker: str) -> list[tuple[int, str]]:
    """(pid, command line) of live processes whose environment carries ``marker``."""
    found = []
    needle = f"{MARKER}={marker}".encode()
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            if needle in (proc / "environ").read_bytes().split(b"\0"):
                cmdline = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode()
                found.append((int(proc.name), cmdline))
        except OSError:
            continue
    return found


def leftovers(marker: str) -> list[str]:
    """Command lines of live processes whose environment carries ``marker``."""
    return [cmdline for _, cmdline in marked(marker)]


def observations_of(rrd: Path) -> dict[tuple[str, int, int | None], dict]:
    """The observation messages a recording kept, by (camera, sequence, frame_index) (None:
    a bracket message)."""
    from space.viz import read_raw

    out = {}
    for msg in read_raw(rrd):
        if msg.key.endswith("/observations"):
            data = json.loads(msg.payload)
            out[data["camera"], data["sequence"], data.get("frame_index")] = data
    return out
