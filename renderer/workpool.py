"""The process's threads: the rendering threads (renderer.tasks.run_tasks) and those for the
scheduling stage's array work (rate searches, pilot pooling), each a pool started once.

The numba kernels release the GIL and numpy's whole-array passes mostly do, so the scheduling
stage's independent pieces run on every core: at 1024^2 it took 2-3 s on one core while the
other waited (the farm's scheduling task holds the job's only queued work; the local renderer's
other threads are idle then too). Every piece computes the same bytes on whichever thread runs
it, so the plan does not depend on the thread count.
"""
from __future__ import annotations

import os
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Callable, Sequence

# below this many pixels the scheduling stage runs on the calling thread: its pieces are then a
# few ms of work each, and on two threads every return from nogil code may wait for the other
# thread's GIL (renderer.wavefront_kernels). Measured, schedule + final_tasks, 1 / 2 threads:
# low mountain 128^2 19 / 21 ms, 256^2 60 / 54 ms, 512^2 346 / 218 ms; Cornell 128^2 16 / 23 ms,
# 256^2 71 / 58 ms
MIN_PARALLEL_PIXELS = 1 << 16

_pools: dict[tuple[str, int], ThreadPoolExecutor] = {}
_pools_lock = threading.Lock()


def default_threads() -> int:
    """The cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def pool(k: int, name: str = "sched") -> ThreadPoolExecutor:
    """The process's pool `name` of k threads, made on first use: a new pool per call started
    its threads anew three times per scheduling step (~5 ms of the low mountain's ~25 ms at
    128^2, measured with cProfile), and for every stage of every job in run_tasks. Callers that
    overlap share a pool: their work takes turns. Pieces run on a pool must not wait on that
    pool themselves (no nesting): the rendering threads have a pool of their own ("render")."""
    with _pools_lock:
        p = _pools.get((name, k))
        if p is None:
            p = _pools[(name, k)] = ThreadPoolExecutor(max_workers=k, thread_name_prefix=f"tolfarm-{name}")
        return p


def threads_for(pixels: int, threads: int | None) -> int:
    """The threads to spread work over `pixels` pixels on: `threads` (None: the process's
    cores), or 1 below MIN_PARALLEL_PIXELS."""
    return 1 if pixels < MIN_PARALLEL_PIXELS else (threads or default_threads())


def run_all(pieces: Sequence[Callable[[], object]], threads: int | None = None) -> list:
    """Each piece's result, in order; on `threads` threads (None: the process's cores), inline
    when that is one."""
    k = threads or default_threads()
    if k <= 1 or len(pieces) <= 1:
        return [f() for f in pieces]
    return list(pool(k).map(lambda f: f(), pieces))


def in_background(fn: Callable[..., object], *args) -> Future:
    """fn(*args) on the process's one "background" thread, now; its Future. For work the calling
    thread needs only later, while it does other work the second core would idle through (the
    scheduling stage's block classes, renderer.local). Nothing on that thread may wait on it."""
    return pool(1, "background").submit(fn, *args)
