"""relupipe.allocator: blocks below 32 MiB come from the heap once the CLI has set glibc's thresholds."""

import subprocess
import sys

import pytest

CHECK = """
import ctypes, sys
import numpy as np
from relupipe.allocator import keep_freed_memory

class Mallinfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
                 "fordblks", "keepcost")]

libc = ctypes.CDLL("libc.so.6")
if not hasattr(libc, "mallinfo2"):  # glibc < 2.33, or another libc
    print("skip 0")
    sys.exit()
libc.mallinfo2.restype = Mallinfo2
applied = keep_freed_memory() if sys.argv[1] == "keep" else None
before = libc.mallinfo2().hblkhd
block = np.ones(1 << 18)  # 2 MiB: glibc's first threshold (128 KiB) would give it its own mmap
print(applied, libc.mallinfo2().hblkhd - before)
"""


def _run(mode: str) -> tuple[str, int]:
    out = subprocess.run([sys.executable, "-c", CHECK, mode], capture_output=True, text=True, check=True)
    applied, mapped = out.stdout.split()
    return applied, int(mapped)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_blocks_below_the_threshold_come_from_the_heap():
    try:
        applied, mapped = _run("keep")
    except OSError as exc:  # no libc.so.6
        pytest.skip(f"no glibc: {exc}")
    if applied == "skip":
        pytest.skip("no glibc mallinfo2")
    _, mapped_default = _run("default")
    assert applied == "True"
    assert mapped_default >= 1 << 21  # without the setting the block is mmapped on its own
    assert mapped == 0
