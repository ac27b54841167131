"""Torch threads from the free cores: the arithmetic, and the governor on synthetic machine readings."""

from __future__ import annotations

import torch

from services.nerf.threads import CpuSnapshot, ThreadGovernor, others_busy_cores, threads_for, torch_threads


def test_other_processes_cpu_is_the_machines_minus_our_own() -> None:
    before = CpuSnapshot(wall_s=0.0, busy_s=100.0, own_s=5.0)
    after = CpuSnapshot(wall_s=2.0, busy_s=103.0, own_s=6.0)  # 3 CPU-s busy in 2 s, 1 of them ours
    assert others_busy_cores(before, after) == 1.0


def test_threads_are_the_whole_free_cores() -> None:
    assert threads_for(2.0, 2) == 2
    assert threads_for(1.75, 2) == 2  # 0.25 of a core taken: still 2
    assert threads_for(1.1, 2) == 1  # one competitor on a 2-core machine
    assert threads_for(0.0, 2) == 1
    assert threads_for(7.9, 4) == 4


class _Machine:
    """Synthetic /proc/stat readings: each `measure()` gives the next snapshot."""

    def __init__(self, *snapshots: CpuSnapshot) -> None:
        self.snapshots, self.calls = list(snapshots), 0

    def measure(self) -> CpuSnapshot:
        self.calls += 1
        return self.snapshots.pop(0)


def test_governor_takes_the_free_cores_and_gives_one_back_when_another_process_starts() -> None:
    machine = _Machine(
        CpuSnapshot(wall_s=0.0, busy_s=100.0, own_s=0.0),
        CpuSnapshot(wall_s=1.0, busy_s=101.0, own_s=1.0),  # only we were busy: 2 cores free
        CpuSnapshot(wall_s=5.0, busy_s=106.0, own_s=3.0),  # too soon to look again
        CpuSnapshot(wall_s=12.0, busy_s=124.0, own_s=11.0),  # 23 CPU-s in 11 s, 10 ours: one core taken
    )
    previous = torch.get_num_threads()
    try:
        governor = ThreadGovernor(max_threads=2, every_s=10.0, probe_s=0.0, cores=2, measure=machine.measure)
        assert governor.history == [2] and torch.get_num_threads() == 2
        governor.check()
        assert governor.history == [2]
        governor.check()
        assert governor.history == [2, 1] and torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(previous)


def test_governor_at_one_thread_measures_nothing_and_warns_once_without_proc_stat() -> None:
    previous = torch.get_num_threads()
    try:
        idle = _Machine()
        governor = ThreadGovernor(max_threads=1, every_s=0.0, probe_s=5.0, cores=2, measure=idle.measure)
        governor.check()
        assert governor.history == [1] and idle.calls == 0  # no probe sleep, no readings
        blind = _Machine(*[CpuSnapshot(wall_s=float(t), busy_s=None, own_s=0.0) for t in range(4)])
        warnings: list[str] = []
        governor = ThreadGovernor(max_threads=2, every_s=1.0, probe_s=0.0, cores=2, measure=blind.measure,
                                  warn=warnings.append)
        governor.check()
        governor.check()
        assert len(warnings) == 1 and "/proc/stat" in warnings[0] and 1 <= torch.get_num_threads() <= 2
    finally:
        torch.set_num_threads(previous)


def test_torch_threads_restores_the_count_after_the_block() -> None:
    previous = torch.get_num_threads()
    with torch_threads(3, max_threads=1, every_s=1.0) as governor:
        assert governor is None and torch.get_num_threads() == 3
    assert torch.get_num_threads() == previous
    with torch_threads("auto", max_threads=1, every_s=1.0) as governor:
        assert isinstance(governor, ThreadGovernor) and torch.get_num_threads() == 1
    assert torch.get_num_threads() == previous
