"""The C allocator's settings for a process that runs pipelines (the CLI, a batch worker).

glibc serves every block of at least ``M_MMAP_THRESHOLD`` bytes (128 KiB at start; raised
dynamically, up to 32 MiB, when such a block is freed, but only until the heap shrinks again)
with its own ``mmap`` and gives it back with ``munmap`` when freed, and it gives the heap's
free top back to the system beyond ``M_TRIM_THRESHOLD``. A stage that allocates the same
few hundred KiB thousands of times (each max-flow graph of the repair's re-cut, the numpy arrays
over a mesh's faces) then pays a fresh page fault for every page of every block: measured on
the knight's three re-cuts, 500k minor faults and 1.3 s of system time out of 8 s, against
19k faults and 0.07 s once blocks below 32 MiB come from the heap and the heap keeps up to
128 MiB of free top (the same labels: the allocator only changes where memory comes from).
The cost is memory kept by the process after a peak (at most the trim threshold above what it
uses), not memory used.
"""

from __future__ import annotations

import ctypes
import sys

#: mallopt parameter numbers (glibc malloc.h)
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3

#: blocks below this come from the heap (glibc's own upper bound for the dynamic threshold)
MMAP_THRESHOLD = 32 * 1024 * 1024
#: free heap top kept for the next allocations
TRIM_THRESHOLD = 128 * 1024 * 1024


def keep_freed_memory() -> bool:
    """Set glibc's mmap and trim thresholds as above; returns whether it did (False on a
    system without glibc's ``mallopt``, where nothing changes)."""
    if not sys.platform.startswith("linux"):
        return False
    try:  # glibc's soname (ctypes.util.find_library would run ldconfig: 90 ms per start)
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    # mallopt returns 1 on success; setting either disables glibc's dynamic adjustment
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
