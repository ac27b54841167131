"""Torch intra-op threads from the cores that other processes leave free.

Intra-op threads meet at a barrier after every kernel. With more threads than free cores one of them is always
waiting for the scheduler while the others spin at the barrier: on a 2-core machine with one CPU-bound process
beside it, 2 threads made 158 training steps where 1 thread made 386. So the trainer measures how busy the machine
is (all CPUs' busy time from /proc/stat minus this process's own CPU time) and runs on the cores left.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import torch

from shared.concurrency import usable_cores

PROC_STAT = Path("/proc/stat")


@dataclass(frozen=True)
class CpuSnapshot:
    wall_s: float
    busy_s: float | None  # busy CPU-seconds of the whole machine, None where /proc/stat is unreadable
    own_s: float  # CPU-seconds of this process (every thread)


def _machine_busy_s() -> float | None:
    try:
        fields = PROC_STAT.read_text().splitlines()[0].split()[1:]
    except (OSError, IndexError):
        return None
    ticks = [int(v) for v in fields[:8]]
    idle = ticks[3] + ticks[4]  # idle + iowait
    return (sum(ticks) - idle) / os.sysconf("SC_CLK_TCK")


def snapshot() -> CpuSnapshot:
    return CpuSnapshot(time.monotonic(), _machine_busy_s(), time.process_time())


def others_busy_cores(before: CpuSnapshot, after: CpuSnapshot) -> float:
    """Cores' worth of CPU that other processes used between two snapshots (the 1-min load average where
    /proc/stat cannot be read, which counts this process too)."""
    wall = after.wall_s - before.wall_s
    if before.busy_s is None or after.busy_s is None or wall <= 0:
        return max(0.0, os.getloadavg()[0] - 1.0)
    return max(0.0, (after.busy_s - before.busy_s - (after.own_s - before.own_s)) / wall)


def threads_for(free_cores: float, max_threads: int) -> int:
    """Whole free cores (a core 70 % free counts), at least 1, at most `max_threads`."""
    return max(1, min(max_threads, int(math.floor(free_cores + 0.3))))


class ThreadGovernor:
    """Keeps torch's intra-op thread count at the free cores: `check()` re-measures every `every_s` seconds.

    `cores` (default: this process's usable cores) and `measure` (default: `snapshot`) are the machine it
    looks at; `warn` hears, once, that /proc/stat cannot be read. At most one thread: nothing is measured."""

    def __init__(self, max_threads: int, every_s: float, probe_s: float = 0.3, *, cores: int | None = None,
                 measure: Callable[[], CpuSnapshot] = snapshot, warn: Callable[[str], None] | None = None) -> None:
        self.cores = cores if cores is not None else usable_cores()
        self.max_threads, self.every_s = min(max_threads, self.cores), every_s
        self.history: list[int] = []
        self._measure, self._warn, self._warned = measure, warn, False
        if self.max_threads <= 1:
            self._set(1)
            return
        self._last = measure()
        time.sleep(probe_s)  # a first look at the machine before the first step
        self._apply(measure())

    def _set(self, threads: int) -> None:
        if not self.history or self.history[-1] != threads:
            torch.set_num_threads(threads)
            self.history.append(threads)

    def _apply(self, now: CpuSnapshot) -> None:
        if (now.busy_s is None or self._last.busy_s is None) and not self._warned:
            self._warned = True
            if self._warn is not None:
                self._warn(f"{PROC_STAT} cannot be read: torch threads follow the load average, which counts "
                           "this process too (set nerf.trainer.threads to a number to fix them)")
        self._set(threads_for(self.cores - others_busy_cores(self._last, now), self.max_threads))
        self._last = now

    def check(self) -> None:
        if self.max_threads <= 1:
            return
        now = self._measure()
        if now.wall_s - self._last.wall_s >= self.every_s:
            self._apply(now)


@contextmanager
def torch_threads(setting: int | str, max_threads: int, every_s: float, warn: Callable[[str], None] | None = None
                  ) -> Iterator[ThreadGovernor | None]:
    """Torch's thread count for the block (a fixed number, or "auto": a governor), restored afterwards."""
    previous = torch.get_num_threads()
    try:
        if setting == "auto":
            yield ThreadGovernor(max_threads, every_s, warn=warn)
        else:
            torch.set_num_threads(int(setting))
            yield None
    finally:
        torch.set_num_threads(previous)
