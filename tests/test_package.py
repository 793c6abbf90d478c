"""What installs: one import package, ``space``, that works without the checkout.

The wheel is built from the repository, installed without ``-e`` into a fresh virtual
environment, and ``space demo`` runs from a folder outside the checkout. The fresh environment
takes the already installed dependencies (numpy, zenoh, rerun…) from this environment's
site-packages through a ``.pth`` line, so the test needs no downloads; the project's own code
comes only from the wheel (this environment's editable-install hook is not loaded there).
"""

from __future__ import annotations

import json
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    dist = tmp_path_factory.mktemp("dist")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(dist), str(ROOT)],
        check=True,
        capture_output=True,
        timeout=600,
    )
    (built,) = dist.glob("*.whl")
    return built


def test_the_wheel_holds_one_package_with_its_data_and_metadata(wheel: Path):
    names = zipfile.ZipFile(wheel).namelist()
    assert names, "the wheel is empty"
    tops = {n.split("/")[0] for n in names}
    (info,) = [t for t in tops if t.endswith(".dist-info")]
    assert tops == {"space", info}, f"top-level entries besides space: {tops}"
    assert info.startswith("space_ired-")
    for needed in (
        "space/py.typed",
        "space/rooms/example.toml",
        "space/schemas/position.json",
        "space/nodes/camera.py",
        "space/calibration/room.py",
        "space/apps/cli.py",
        f"{info}/licenses/LICENSE",
    ):
        assert needed in names, f"{needed} is not in {wheel.name}"
    metadata = zipfile.ZipFile(wheel).read(f"{info}/METADATA").decode()
    assert "Name: space-ired" in metadata and "License-Expression: MIT" in metadata
    entry = zipfile.ZipFile(wheel).read(f"{info}/entry_points.txt").decode()
    assert "space = space.apps.cli:main" in entry


def test_the_installed_wheel_runs_the_demo_outside_the_checkout(
    wheel: Path, room_calibration, tmp_path: Path
):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    python = venv / "bin" / "python"
    subprocess.run(
        [str(python), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    site = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True, capture_output=True, text=True,
    ).stdout.strip()  # fmt: skip
    (Path(site) / "space_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()

    where = subprocess.run(
        [str(python), "-c", "import space.nodes.camera as m, space.config as c; "
         "print(m.__file__); print(c.EXAMPLE_ROOM.is_file())"],
        cwd=elsewhere, check=True, capture_output=True, text=True,
    ).stdout.split()  # fmt: skip
    assert Path(where[0]).is_relative_to(venv), f"space imported from {where[0]}, not the wheel"
    assert where[1] == "True", "the example room is not installed with the package"

    calibration = room_calibration.path.parent / "calibration"
    proc = subprocess.run(
        [str(venv / "bin" / "space"), "demo", "--seconds", "3", "--json",
         "--calibration-dir", str(calibration), "--rrd", str(elsewhere / "demo.rrd")],
        cwd=elsewhere, capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads(proc.stdout)
    assert set(summary["robots"]) == {r.id for r in room_calibration.robots}
    assert summary["robots"], "nothing to check"
    for robot, figures in summary["robots"].items():
        assert figures["identity_bound"], f"{robot} was never identified"
        assert figures["samples"] > 0 and figures["rmse_m"] < 0.002, (robot, figures)
    assert (elsewhere / "demo.rrd").stat().st_size > 0
