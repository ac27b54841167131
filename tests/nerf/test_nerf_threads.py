"""Torch threads from the free cores: the arithmetic, and a governor beside CPU-bound processes."""

from __future__ import annotations

import subprocess
import sys

import torch

from services.nerf.threads import CpuSnapshot, ThreadGovernor, others_busy_cores, threads_for, torch_threads, usable_cores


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


def test_governor_takes_one_thread_beside_a_process_on_every_core() -> None:
    spin = "import time\nt = time.time()\nwhile time.time() - t < 20: pass\n"
    procs = [subprocess.Popen([sys.executable, "-c", spin]) for _ in range(usable_cores())]
    try:
        previous = torch.get_num_threads()
        with torch_threads("auto", max_threads=usable_cores(), every_s=1.0) as governor:
            assert isinstance(governor, ThreadGovernor) and governor.history == [1]
            assert torch.get_num_threads() == 1
        assert torch.get_num_threads() == previous
    finally:
        for p in procs:
            p.kill()
            p.wait()
