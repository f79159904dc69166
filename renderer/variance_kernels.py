"""Numba kernels of renderer.variance.variance and renderer.variance.cost: Var[F] and C of every
pixel in one pass each.

The same operations in the same order as the numpy forms there (which stay the reference for
other shapes), so the plans keep their bytes: running products of r and p column by column, the
strata's clipped B(k) credit on V_1*, each level's term P_i (V_i* + kappa_i H*_{i-1}) / R_i (or
t_i R_i P_i), and the terms summed in level order, as numpy reduces a short row.
"""
from __future__ import annotations

import math

from numba import njit


@njit(cache=True, inline="always")
def clipped_b(Bq, V1, k):
    """B(k) of one pixel (Bq (K_MODEL - 1,), column k - 2), clipped to [-V1 / (k - 1), V1]; 0
    below k = 2; k > K_MODEL takes B(K_MODEL) (renderer.variance.strata_reduction)."""
    if not k >= 2.0:
        return 0.0
    kmax = Bq.shape[0] + 1
    col = int(min(max(k, 2.0), float(kmax))) - 2
    return min(max(Bq[col], -V1 / (col + 1.0)), V1)


@njit(cache=True, inline="always")
def _kb(Bq, V1, k):
    """k B(k) of one pixel (clipped_b)."""
    if not k >= 2.0:
        return 0.0
    return k * clipped_b(Bq, V1, k)


@njit(cache=True, nogil=True)
def variance_into(V0, Vs, Hs, p, r, B, strata, out):
    """out (n,) = Var[F] at rates r; V0 (n,), Vs, Hs, p, r (n, L) float64; B (n, K_MODEL - 1),
    read only where strata (the first split's children stratified)."""
    n, L = Vs.shape
    for q in range(n):
        P = 1.0
        R = 1.0
        total = 0.0
        for i in range(L):
            ri = r[q, i]
            P = p[q, i] if i == 0 else P * p[q, i]
            R = ri if i == 0 else R * ri
            fr = ri if ri < 1.0 else ri - math.floor(ri)
            kap = fr * (1.0 - fr) / ri
            v = Vs[q, i]
            if i == 0 and strata:
                lo = math.floor(ri)
                f1 = ri - lo
                beta = ((1.0 - f1) * _kb(B[q], v, lo) + f1 * _kb(B[q], v, lo + 1.0)) / ri
                v = v - (beta if ri >= 1.0 else 0.0)
            term = P * (v + kap * Hs[q, i]) / R
            total = term if i == 0 else total + term
        out[q] = V0[q] + total


@njit(cache=True, nogil=True)
def cost_into(t, p, r, out):
    """out (n,) = renderer.variance.cost's numpy expression, pixel by pixel: the running product
    of r_i p_i column by column, t_0 plus the levels' t_i times it summed in level order (as numpy
    reduces a short row: from the first term). t (n, L + 1), p, r (n, L); the same bytes in one
    pass where numpy made ~6 whole-image temporaries (0.5 ms a call at 128^2, 28 ms at 1024^2)."""
    n, L = r.shape
    for q in range(n):
        s = 0.0
        e = 1.0
        for i in range(L):
            x = r[q, i] * p[q, i]
            e = x if i == 0 else e * x
            term = t[q, i + 1] * e
            s = term if i == 0 else s + term
        out[q] = t[q, 0] + s
