"""Numba kernels of the tracer's task set-up: expected breadth per pixel and the cut into chunks.

The same operations as the numpy passes they replace (renderer.tracer's original _chunks), in one
pass each instead of ~25 numpy calls per task (~0.25 ms of Python per task, more than a small
task's tracing); float floor division as numpy computes it (`floor_divide`), so every chunk holds
exactly the samples it held before.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def floor_divide(a, b):
    """a // b for floats as numpy's floor_divide computes it (fmod, then the quotient snapped to
    the nearest integer), b != 0."""
    mod = np.fmod(a, b)
    div = (a - mod) / b
    if mod:
        if (b < 0.0) != (mod < 0.0):
            div -= 1.0
    if div:
        floordiv = math.floor(div)
        if div - floordiv > 0.5:
            floordiv += 1.0
        return floordiv
    return math.copysign(0.0, a / b)


@njit(cache=True, nogil=True)
def expected_breadth(rates):
    """Upper estimate of rays per camera sample per level, (n,), to size chunks: for each row of
    rates (n, L) the largest product of its first levels' rates, each at least 1 (1 where L = 0)."""
    out = np.empty(rates.shape[0])
    for j in range(rates.shape[0]):
        prod = 1.0
        best = 1.0
        for i in range(rates.shape[1]):
            prod = prod * max(rates[j, i], 1.0)
            if prod > best:
                best = prod
        out[j] = best
    return out


@njit(cache=True, nogil=True)
def chunk_pieces(sample_count, breadth, chunk_rays):
    """The runs ("pieces") of each chunk (see renderer.tracer._chunks): (slot (P,) int32, first
    sample offset (P,) int64, samples (P,) int64, chunk_start (C + 1,) int64: chunk c holds pieces
    chunk_start[c] .. chunk_start[c + 1] - 1). chunk_rays > 0."""
    n = sample_count.shape[0]
    per_piece = np.empty(n, np.int64)
    cost = np.empty(n)
    total = 0
    last_cost = -1.0
    last_pp = np.int64(1)
    for i in range(n):
        cost[i] = breadth[i] if breadth[i] > 1.0 else 1.0
        # neighbours mostly share a breadth (a block's pixels, a tile at rate 1): fmod is the
        # cost of this loop (~27 ns a pixel with it each time)
        if cost[i] != last_cost:
            pp = np.int64(floor_divide(float(chunk_rays), cost[i]))
            last_cost, last_pp = cost[i], (pp if pp > 1 else np.int64(1))
        per_piece[i] = last_pp
        if sample_count[i] > 0:
            total += 1 if sample_count[i] <= last_pp else -(-sample_count[i] // last_pp)
    slot = np.empty(total, np.int32)
    first = np.empty(total, np.int64)
    count = np.empty(total, np.int64)
    chunk_start = np.empty(total + 1, np.int64)
    n_chunks = 0
    q = 0
    running = 0.0
    prev_chunk = np.int64(0)
    for i in range(n):
        if sample_count[i] <= 0:
            continue
        pieces = 1 if sample_count[i] <= per_piece[i] else -(-sample_count[i] // per_piece[i])
        for k in range(pieces):
            f = k * per_piece[i]
            c = min(per_piece[i], sample_count[i] - f)
            piece_cost = c * cost[i]
            running += piece_cost
            # the chunk index only grows with the running cost: below (prev + 1) x chunk_rays,
            # less a margin far wider than the division's rounding, it is the previous one
            x = running - piece_cost
            if q > 0 and x < (prev_chunk + 1) * float(chunk_rays) * (1.0 - 1e-9):
                chunk = prev_chunk
            else:
                chunk = np.int64(floor_divide(x, float(chunk_rays)))
            if q == 0 or chunk != prev_chunk:
                chunk_start[n_chunks] = q
                n_chunks += 1
            prev_chunk = chunk
            slot[q], first[q], count[q] = i, f, c
            q += 1
    chunk_start[n_chunks] = q
    return slot, first, count, chunk_start[:n_chunks + 1]
