"""Numba kernels of the pilot's degrees of freedom (renderer.pilot._effective_dof) and the Jensen
factor they give (renderer.budget.jensen_factor), element by element: the numpy expressions'
operations in the same order, so the same bytes, in one pass each where numpy made ~5 whole-array
passes (~20-30 us each on the sparse round's 4096 cells)."""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def effective_dof_into(own, k, out):
    """out = (own + k)^2 / own where own > 0, else inf (own (n,) float64 dof, clipped at 0 first:
    which leaves the same answer, as neither a negative nor a NaN own is > 0). (x^2 as numpy's
    x ** 2: x x.)"""
    for i in range(own.shape[0]):
        o = own[i]
        if o > 0.0:
            s = o + k
            out[i] = (s * s) / o
        else:
            out[i] = np.inf


@njit(cache=True, nogil=True)
def jensen_into(nu, out):
    """out = 1 where nu is inf (either sign), else nu / (nu - 2) where nu > 4, else 2 (nu (n,))."""
    for i in range(nu.shape[0]):
        x = nu[i]
        if np.isinf(x):
            out[i] = 1.0
        elif x > 4.0:
            out[i] = x / (x - 2.0)
        else:
            out[i] = 2.0
