"""Process-wide allocator setting for the wavefront buffers.

Every level of every chunk allocates ray arrays of tens of MB. glibc serves allocations that large
with fresh mmap()s and returns them on free, so each level page-faults its buffers in anew
(measured: 25% of the spawn kernel's time). Raising the mmap and trim thresholds keeps the freed
memory in the heap for the next level to reuse. Harmless where glibc is absent.
"""
from __future__ import annotations

import ctypes
import ctypes.util

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_MMAP_THRESHOLD = 1 << 30  # bytes: allocations below this come from the heap
_TRIM_THRESHOLD = (1 << 31) - 1  # bytes of free heap kept before returning memory to the OS

_done = False


def keep_large_buffers() -> bool:
    """Apply the thresholds once per process; True if glibc accepted them."""
    global _done
    if _done:
        return True
    name = ctypes.util.find_library("c")
    if not name:
        return False
    try:
        libc = ctypes.CDLL(name)
        ok = libc.mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD) == 1
        ok = libc.mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD) == 1 and ok
    except (OSError, AttributeError):
        return False
    _done = ok
    return ok
