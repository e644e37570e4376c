"""Keep freed memory in the process, so a loop that frees and re-allocates the same large tensors
does not pay the kernel for fresh pages on every iteration.

glibc serves an allocation above its mmap threshold (at most 32 MiB) with a fresh `mmap` and
returns it to the kernel on `free`; the next iteration's tensor of the same size then page-faults
and zero-fills every page again. A training step of the tiny preset allocates hundreds of MB of
activations and gradients this way: on a 2-core CPU the page faults cost about a third of the step
(8.4 s vs 12.8 s per 64 windows, 1 thread, measured with the environment variables
`MALLOC_MMAP_MAX_=0 MALLOC_TRIM_THRESHOLD_=1e11`, which `keep_freed_memory` sets from inside).
The price: the process keeps its peak heap instead of returning it between steps.
"""

from __future__ import annotations

import ctypes
import ctypes.util

M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
M_MMAP_MAX = -4
TRIM_ABOVE_BYTES = 2**31 - 1  # the largest value mallopt takes: free heap top below 2 GiB is kept


def keep_freed_memory() -> bool:
    """Turn off glibc's mmap for large blocks and its heap trimming; True when applied (glibc only)."""
    name = ctypes.util.find_library("c")
    if not name:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl, macOS): nothing to tune
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    trim = mallopt(M_TRIM_THRESHOLD, TRIM_ABOVE_BYTES)
    no_mmap = mallopt(M_MMAP_MAX, 0)
    return bool(trim and no_mmap)
