"""Run a ``space`` command in this process (the real entry point, without a new interpreter's
start-up): its exit status and what it printed, like ``subprocess.run``'s result."""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass

from space.apps.cli import main


@dataclass(frozen=True)
class Ran:
    returncode: int
    stdout: str
    stderr: str


def run_space(*argv: str) -> Ran:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(argv))
    return Ran(code, out.getvalue(), err.getvalue())
