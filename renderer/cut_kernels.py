"""Numba kernel of the final stage's cut into tasks (renderer.job.cut_tasks): its pieces.

The same operations as the numpy passes it replaces (~15 over arrays of one entry per pixel or
piece: ~100 ms of a 1024^2 job's cut, made once for the final stage and once for its second
round), in one pass, with float floor division as numpy computes it, so every task holds exactly
the samples it held before.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from .chunk_kernels import floor_divide


@njit(cache=True, nogil=True)
def cut_pieces(N, cost, size):
    """Pieces of the pixels' samples, in pixel order, for tasks of about `size` predicted rays.

    N (n,) int64 samples per pixel; cost (n,) float64 rays per sample (>= 1); a pixel's samples
    go in pieces of per = max(1, floor(size / cost)) samples (the last one shorter). Returns
    (pixel (k,) index into N, start (k,) first sample of the piece within the pixel's, count (k,),
    task (k,) = floor((rays of the pieces before) / size)), all int64."""
    n = N.shape[0]
    per = np.empty(n, np.int64)
    total = 0
    for i in range(n):
        p = max(1.0, math.floor(size / cost[i]))
        per[i] = np.int64(p)
        if N[i] > 0:
            total += 1 if N[i] <= per[i] else -(-N[i] // per[i])  # (most pixels fit one piece)
    pixel = np.empty(total, np.int64)
    start = np.empty(total, np.int64)
    count = np.empty(total, np.int64)
    task = np.empty(total, np.int64)
    acc = 0.0
    k = 0
    for i in range(n):
        s = 0
        while s < N[i]:
            c = min(per[i], N[i] - s)
            rays = c * cost[i]
            acc += rays  # numpy's cumsum, then the piece's own rays taken off again
            pixel[k], start[k], count[k] = i, s, c
            before = acc - rays
            q = before / size
            # numpy's floor_divide (fmod, ~20 ns) differs from floor(q) only where the division
            # rounded across an integer: away from one, floor(q) is its answer
            f = math.floor(q)
            task[k] = np.int64(f if 1e-9 < q - f < 1.0 - 1e-9 else floor_divide(before, size))
            k += 1
            s += per[i]
    return pixel, start, count, task
