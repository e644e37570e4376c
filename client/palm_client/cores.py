"""How many CPU cores this process may use, and how many of them the model's torch threads take.

palm-serve runs the model on torch's intra-op threads and answers on its own I/O threads (the
ZeroMQ I/O thread, gRPC's handlers, the decode pool). When torch takes every core, its OpenMP
threads keep spinning after each step and the I/O threads wait for a core, so a short step's reply
is late. `model_threads` leaves one core to the I/O threads where there are enough cores to spare.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

# With this many usable cores or more, one is left to the I/O threads; below it, every core runs
# the model (on 2 cores a paper step needs both; README "Performance" has the measurement)
RESERVE_IO_CORE_FROM = 3
CGROUP_CPU_MAX = Path("/sys/fs/cgroup/cpu.max")  # cgroup v2: "QUOTA PERIOD" or "max PERIOD"


def cgroup_cpu_limit(path: Path = CGROUP_CPU_MAX) -> int | None:
    """The cgroup v2 CPU quota in whole cores (rounded up; a container's --cpus), or None if unlimited."""
    try:
        quota, period = path.read_text().split()[:2]
    except (OSError, ValueError):
        return None
    if quota == "max":
        return None
    try:
        return max(1, math.ceil(int(quota) / int(period)))
    except (ValueError, ZeroDivisionError):
        return None


def usable_cores() -> int:
    """Cores this process may run on: its CPU affinity, capped by a cgroup CPU quota."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    limit = cgroup_cpu_limit()
    return min(cores, limit) if limit else cores


def model_threads(cores: int) -> int:
    """Torch threads for a server on `cores` usable cores: all of them, or all but one for the I/O threads."""
    if cores < 1:
        raise ValueError(f"cores: expected at least 1, got {cores}")
    return cores - 1 if cores >= RESERVE_IO_CORE_FROM else cores
