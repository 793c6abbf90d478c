"""Progress bars for long calibration steps: ``tqdm`` when it is installed, otherwise a line
on stderr every tenth of the way."""

from __future__ import annotations

import sys
from typing import Any


class _Lines:
    def __init__(self, total: int, desc: str) -> None:
        self.total, self.desc, self.done, self.shown = max(total, 1), desc, 0, -1

    def update(self, n: int = 1) -> None:
        self.done += n
        tenth = 10 * self.done // self.total
        if tenth != self.shown:
            self.shown = tenth
            print(f"  {self.desc}: {self.done}/{self.total}", file=sys.stderr, flush=True)

    def close(self) -> None:
        return None


def bar(total: int, desc: str) -> Any:
    """An object with ``update(n=1)`` and ``close()`` showing progress towards ``total``."""
    try:
        from tqdm import tqdm
    except ImportError:
        return _Lines(total, desc)
    return tqdm(total=total, desc=desc, file=sys.stderr, leave=False)
