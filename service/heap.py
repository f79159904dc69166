"""The process's C heap: giving its free pages back to the OS after a whole-image piece of work.

glibc serves allocations below its mmap threshold (which grows to 32 MB once a larger block is
freed) from the heap and keeps the pages when they are freed. A worker's scheduling or
verification task and the API's merge of a job's results allocate many such arrays at once, so a
process went on holding its largest job's peak: an idle worker 9 GB after a 4096^2 job, beside
the API's 7 GB and Redis's 8 GB, until the host ran out of memory (a bad-input sweep, session 26).
"""
from __future__ import annotations

import ctypes
import ctypes.util

_LIBC_NAME = ctypes.util.find_library("c")
_trim = getattr(ctypes.CDLL(_LIBC_NAME), "malloc_trim", None) if _LIBC_NAME else None

# below this many pixels a merge's arrays are a few MB and trimming (a pass over the heap) is
# not worth its time after every request
TRIM_PIXELS = 1 << 20


def release_free_memory() -> None:
    """malloc_trim(0): return every free page of the heap (glibc only; elsewhere nothing to do)."""
    if _trim is not None:
        _trim(0)
