"""keep_freed_memory: a freed large block is reused by the next allocation of its size instead of
being returned to the kernel and page-faulted in again (run in a child: it changes the process)."""

import subprocess
import sys

CHILD = r"""
import resource, sys
import numpy as np
from palm.allocator import keep_freed_memory

def faults_of_one_block():
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    a = np.ones(64 * 2**20, dtype=np.uint8)  # 64 MiB: above glibc's largest mmap threshold
    del a
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before

if sys.argv[1] == "keep":
    assert keep_freed_memory()
faults_of_one_block()  # the first block always faults its pages in
print(faults_of_one_block())
"""


def _second_block_faults(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", CHILD, mode], capture_output=True, text=True, check=True)
    return int(out.stdout.strip())


def test_kept_memory_is_reused_without_page_faults():
    default = _second_block_faults("default")
    assert default >= 16  # mmapped afresh: 64 MiB faults in again (>= 32 faults even with 2 MiB huge pages)
    assert _second_block_faults("keep") <= default // 8  # reused from the heap
