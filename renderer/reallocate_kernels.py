"""Numba kernels of the second round (renderer.reallocate): the Lagrange search's terms and the
neighbours' estimates."""
from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def mean_error(u, N1, g, lam):
    """mean over q of u_q / max(N1_q, lam g_q, 1e-300), all (m,) float64 (m >= 1): the image's
    relMSE at lambda, in one pass, summed in order."""
    s = 0.0
    for q in range(u.shape[0]):
        s += u[q] / max(max(N1[q], lam * g[q]), 1e-300)
    return s / u.shape[0]


@njit(cache=True, nogil=True)
def _bisect_lambda(u, N1, g, target):
    """The bisection of solve_lambda_kernel, to 1e-12 relative: its fallback where Newton's
    steps give no lambda (the target out of reach: it returns ~1e300)."""
    lo, hi = 0.0, 1.0
    while mean_error(u, N1, g, hi) > target and hi < 1e300:
        hi *= 2.0
    while hi - lo > 1e-12 * hi:
        mid = 0.5 * (lo + hi)
        if mean_error(u, N1, g, mid) > target:
            lo = mid
        else:
            hi = mid
    return hi


@njit(cache=True, nogil=True)
def _sum_and_slope(u, N1, g, y):
    """(sum over q of u_q / max(N1_q, g_q / y), its slope in y) at y = 1 / lambda >= 0: the
    terms where g_q / y is the max are u_q y / g_q, the others u_q / N1_q (flat)."""
    F = 0.0
    s = 0.0
    for q in range(u.shape[0]):
        if g[q] > 0.0 and N1[q] * y < g[q]:
            F += u[q] * y / g[q]
            s += u[q] / g[q]
        else:
            F += u[q] / max(N1[q], 1e-300)
    return F, s


@njit(cache=True, nogil=True)
def solve_lambda_kernel(u, N1, g, target):
    """renderer.reallocate.solve_lambda: the smallest lambda with mean_error <= target, from
    above, to ~1e-13 relative (0.0 if lambda = 0 meets it), in one call.

    In y = 1 / lambda each term min(u_q / N1_q, u_q y / g_q) is concave and piecewise linear,
    so their sum is too, and Newton's steps from y = 0 (lambda = inf) rise to the root without
    passing it: each lands where the tangent meets the target, at or below the sum there. The
    bisection it replaces took ~45 passes over the pixels (0.43 ms a call at 8192 pixels, two
    calls a check), Newton ~8 (0.08 ms); both agree to 1e-11 (tests/renderer/test_reallocate.py)."""
    m = u.shape[0]
    if m == 0 or mean_error(u, N1, g, 0.0) <= target:
        return 0.0
    goal = target * m
    y = 0.0
    for _ in range(200):
        F, s = _sum_and_slope(u, N1, g, y)
        gap = goal - F
        if s <= 0.0 or gap <= 1e-14 * goal:
            break
        step = y + gap / s
        if not step > y:
            break
        y = step
    if y > 0.0:
        lam = 1.0 / y
        for _ in range(8):  # the sum was in another order than mean_error's: its rounding
            if mean_error(u, N1, g, lam) <= target:
                return lam
            lam *= 1.0 + 1e-13
    return _bisect_lambda(u, N1, g, target)


@njit(cache=True, nogil=True)
def estimates_into(u, pred, ok, width, height, offsets, out):
    """out (n,) = renderer.reallocate.estimates' numpy expression, pixel by pixel: the means of u
    and pred over the neighbours at offsets ((k, 2) int64 (dy, dx)) where ok, summed in the
    offsets' order from 0.0 with 0.0 for a neighbour outside the image or not ok (as its padded,
    masked arrays do), then sqrt(window * ratio). The same operations in the same order: the same
    bytes, in one pass where numpy made ~40 over the image (0.25 s of a 1024^2 check)."""
    for y in range(height):
        for x in range(width):
            su = 0.0
            sb = 0.0
            sc = 0.0
            for j in range(offsets.shape[0]):
                yy = y + offsets[j, 0]
                xx = x + offsets[j, 1]
                if 0 <= yy < height and 0 <= xx < width and ok[yy * width + xx]:
                    q = yy * width + xx
                    su += u[q]
                    sb += pred[q]
                    sc += 1.0
                else:
                    su += 0.0
                    sb += 0.0
            p = y * width + x
            d = max(sc, 1.0)
            w = su / d
            b = sb / d
            window = w if sc > 0.0 else pred[p]
            ratio = pred[p] * w / b if (sc > 0.0 and b > 0.0) else pred[p]
            out[p] = math.sqrt(window * ratio)


@njit(cache=True, nogil=True)
def first_round_into(N, share, least, u, out):
    """out (n,) int64 = renderer.reallocate.first_round's numpy expression, element for element:
    floor(share N + u) within [min(N, least), N] where N > 0, else 0 (one pass; the numpy
    expression's six whole-image temporaries took ~13 ms at 1024^2)."""
    for i in range(N.shape[0]):
        n = N[i]
        if n > 0:
            v = np.floor(share * float(n) + u[i])
            v = max(v, float(min(n, least)))
            out[i] = np.int64(min(v, float(n)))
        else:
            out[i] = 0


@njit(cache=True, nogil=True)
def topped_up_into(wanted, N1, N, jitter, max_factor, n_max, out):
    """out (n,) int64 = renderer.reallocate.topped_up's numpy expression, element for element:
    max(N1, floor(wanted + jitter)) capped at min(max(max_factor N, N1), n_max), less N1, at
    least 0 (wanted may be inf; a NaN gets no samples rather than numpy's undefined cast)."""
    for i in range(N1.shape[0]):
        n1 = float(N1[i])
        total = max(n1, np.floor(wanted[i] + jitter[i]))
        cap = min(max(max_factor * float(N[i]), n1), n_max)
        v = min(total, cap) - n1
        out[i] = np.int64(v) if v > 0 else 0
