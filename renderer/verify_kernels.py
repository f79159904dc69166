"""Numba kernels of the one-round verification (renderer.verify.verify): its per-pixel passes.

verify's numpy form made ~20 whole-image temporaries, ~0.33 ms of the low mountain's ~23 ms job
at 128^2 (after a final stage of ~12 ms, with the second core idle). These are the same
operations in the same order, pixel by pixel, so the same bytes; the image-wide sums between the
two passes stay numpy's (its pairwise sums, which a loop would round differently).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def terms_into(weight, count, var_pixel, measured, own, meas, pred):
    """Per pixel q: own = e var_pixel (e = weight where finite, else 0); where q is measurable
    (count >= 2, var_pixel > 0, e > 0) meas = measured and pred = own, else 0 both. All (n,)
    float64 but count (int64). Returns the number of measurable pixels."""
    m = 0
    for q in range(weight.shape[0]):
        e = weight[q] if math.isfinite(weight[q]) else 0.0
        own[q] = e * var_pixel[q]
        if count[q] >= 2 and var_pixel[q] > 0.0 and e > 0.0:
            m += 1
            meas[q] = measured[q]
            pred[q] = own[q]
        else:
            meas[q] = 0.0
            pred[q] = 0.0
    return m


@njit(cache=True, nogil=True, error_model="numpy")  # x / 0 as numpy: inf or NaN, no exception
def extra_into(M, P, own_sum, n, meas, pred, own, var_pixel, N, u, target, max_factor, slack, n_max, out):
    """Each pixel's top-up (out (n,) int64) from its leave-one-out factor, verify's formula:
    k_p = (M - meas) / (P - pred), predicted_p = (own_sum - own) / max(n - 1, 1), f_p =
    min(k_p (0 where not finite or P - pred <= 0) predicted_p / target, max_factor), and where
    f_p > 1 + slack and var_pixel > 0, floor(N (f_p - 1) + u) capped at n_max - N (>= 0)."""
    denom = float(max(n - 1, 1))
    for q in range(meas.shape[0]):
        k_p = (M - meas[q]) / (P - pred[q])
        predicted_p = (own_sum - own[q]) / denom
        f = (k_p if (math.isfinite(k_p) and P - pred[q] > 0.0) else 0.0) * predicted_p / target
        f = min(f, max_factor)
        x = 0.0
        if f > 1.0 + slack and var_pixel[q] > 0.0:
            x = math.floor(N[q] * (f - 1.0) + u[q])
        out[q] = np.int64(min(x, float(max(n_max - N[q], 0))))
