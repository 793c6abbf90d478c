"""Helpers for the tests that run ``space demo`` as a process (test_demo, test_netns).

``demo_command`` builds the command line; ``reference_run`` runs the small loopback demo that
several tests look at, once per test session; ``leftovers`` finds processes still carrying a
run's environment marker (every node inherits the demo's environment).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import uuid
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MARKER = "SPACE_DEMO_TEST_RUN"
# The small room the process tests run: two cameras, one robot, long enough for its identity
# to be bound (about 1.7 s of room time) and a few seconds of identified positions after.
SMALL = ("--cameras", "2", "--robots", "1", "--seconds", "3.5")


@dataclass
class DemoRun:
    returncode: int
    stdout: str
    stderr: str
    rrd: Path
    positions: Path
    marker: str

    @property
    def summary(self) -> dict:
        return json.loads(self.stdout)

    def position_messages(self) -> list[dict]:
        return [json.loads(line) for line in self.positions.read_text().splitlines()]


def demo_command(calibration_dir: Path, out: Path, *extra: str) -> list[str]:
    return [
        sys.executable, "-m", "space.demo", *SMALL, "--json",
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
    done = subprocess.run(
        [*prefix, *demo_command(calibration_dir, out, *extra)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout_s,
    )  # fmt: skip
    return DemoRun(done.returncode, done.stdout, done.stderr, out / "demo.rrd",
                   out / "positions.jsonl", marker)  # fmt: skip


_REFERENCE: dict[str, DemoRun] = {}


def reference_run(tmp_path_factory: pytest.TempPathFactory, calibration_dir: Path) -> DemoRun:
    """The small demo on loopback, run once per session."""
    if "run" not in _REFERENCE:
        out = tmp_path_factory.mktemp("demo-loopback")
        _REFERENCE["run"] = run_demo_process(calibration_dir, out)
    return _REFERENCE["run"]


def leftovers(marker: str) -> list[str]:
    """Command lines of live processes whose environment carries ``marker``."""
    found = []
    needle = f"{MARKER}={marker}".encode()
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            if needle in (proc / "environ").read_bytes().split(b"\0"):
                found.append((proc / "cmdline").read_bytes().replace(b"\0", b" ").decode())
        except OSError:
            continue
    return found


def observations_of(rrd: Path) -> dict[tuple[str, int], dict]:
    """The observation messages a recording kept, by (camera, sequence)."""
    from space.viz import read_raw

    out = {}
    for msg in read_raw(rrd):
        if msg.key.endswith("/observations"):
            data = json.loads(msg.payload)
            out[data["camera"], data["sequence"]] = data
    return out
