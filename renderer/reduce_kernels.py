"""Numba kernels of numpy reductions the scheduling stage makes on small arrays, the same results
without numpy's per-call and per-row overhead: column sums of a 2-D array, a.sum(axis=0) (it
sums (n, 2-3) arrays down their columns on the sparse round's 4096 cells: ~50-60 us each in
numpy, ~5 here), and np.all(np.isfinite(a)) (~6 us a check, a dozen a schedule; ~1.5 here)."""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def column_sums_into(a, out):
    """out[c] = sum of a[:, c] over the rows in order from 0 (a (n, k) C-contiguous): numpy's
    a.sum(axis=0) for k >= 2, whose inner loop runs along a row and adds the rows in turn (k = 1
    is a column of its own, which numpy sums pairwise: column_sums leaves it to numpy). Integer
    sums are exact in any order."""
    for c in range(a.shape[1]):
        out[c] = 0
    for i in range(a.shape[0]):
        for c in range(a.shape[1]):
            out[c] += a[i, c]


def column_sums(a: np.ndarray) -> np.ndarray:
    """a.sum(axis=0) of a 2-D float64 or int64 array, the same bytes (column_sums_into;
    tests/renderer/test_rates.py)."""
    a = np.asarray(a)
    if a.ndim != 2 or a.dtype not in (np.float64, np.int64) or (a.shape[1] < 2 and a.dtype == np.float64):
        return a.sum(axis=0)
    out = np.empty(a.shape[1], a.dtype)
    column_sums_into(np.ascontiguousarray(a), out)
    return out


@njit(cache=True, nogil=True)
def _all_finite(a):
    for i in range(a.shape[0]):
        if not np.isfinite(a[i]):
            return False
    return True


def all_finite(a: np.ndarray) -> bool:
    """bool(np.all(np.isfinite(a))) of a float64 array (any shape; other dtypes: numpy's)."""
    a = np.asarray(a)
    if a.dtype != np.float64:
        return bool(np.all(np.isfinite(a)))
    return bool(_all_finite(np.ascontiguousarray(a).reshape(-1)))
