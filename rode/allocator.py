"""Keep a learner's freed tensor memory for its next update instead of handing it back.

Every update allocates and frees the same large activations (at T150 a projected GRU input is
30 MB). glibc serves blocks that size with a fresh ``mmap`` and returns them on free, and trims
freed memory at the heap's top, so each update touched its activations' pages anew: 20-45K
page faults an update, 10-16% of a one-thread T150 update (``benchmarks/README.md``). Raising
both thresholds keeps the memory in the heap, to be reused the next time. The process then
holds its peak, which a learner reaches every update anyway: the peak RSS did not change.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import platform

M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 1 << 30  # blocks at least this large still come from mmap
TRIM_THRESHOLD = 2**31 - 1  # freed memory at the heap's top kept up to this much


@functools.cache
def keep_freed_memory() -> bool:
    """Set the thresholds for this process once; False where the C library is not glibc."""
    if platform.libc_ver()[0] != "glibc":
        return False
    libc = ctypes.CDLL(ctypes.util.find_library("c"))
    libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    # Both or neither: a fixed trim threshold alone also fixes the mmap one at its 128 KB
    # default, and every activation would be mapped and faulted afresh.
    return bool(libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(
        libc.mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD)
    )
