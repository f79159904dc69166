"""Numba kernels of the second round (renderer.reallocate): the Lagrange search's terms and the
neighbours' estimates."""
from __future__ import annotations

import math

from numba import njit


@njit(cache=True, nogil=True)
def error_terms(u, N1, g, lam, out):
    """out = u / max(N1, lam g, 1e-300), all (m,) float64: each pixel's relMSE term at lambda,
    in one pass (numpy took three, with two temporaries, per bisection step: ~100 steps a job,
    0.2 s at 1024^2). The same IEEE operations as np.maximum and the division: the same bytes."""
    for q in range(u.shape[0]):
        d = max(max(N1[q], lam * g[q]), 1e-300)
        out[q] = u[q] / d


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
