"""A CPU-bound competing process for load benchmarks: one Python loop spinning on one core."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager

SPIN = "while True:\n    pass\n"


@contextmanager
def competing_process(enabled: bool = True) -> Iterator[subprocess.Popen | None]:
    """While the block runs, one process spins on a core (nothing when not `enabled`)."""
    if not enabled:
        yield None
        return
    proc = subprocess.Popen([sys.executable, "-c", SPIN])
    try:
        yield proc
    finally:
        proc.kill()
        proc.wait()
