"""The Rerun command-line program shipped with the SDK, which serves the web viewer and
finalises .rrd files, and the environment it runs in (no telemetry).
"""

from __future__ import annotations

import os
from pathlib import Path

from space.viz.names import VizError


def rerun_cli() -> list[str]:
    """The Rerun command-line program shipped with the SDK (``RERUN_CLI_PATH`` overrides)."""
    import rerun_cli as package

    path = os.environ.get("RERUN_CLI_PATH") or str(Path(package.__file__).parent / "rerun")
    if not Path(path).is_file():
        raise VizError(f"the rerun command-line program is missing at {path}")
    return [path]


def quiet_env() -> dict[str, str]:
    """The environment for the Rerun program: this one, telemetry off."""
    return {**os.environ, "RERUN_TELEMETRY_ENABLED": "false"}
