"""Numba kernel of the second round's Lagrange search (renderer.reallocate.solve_lambda)."""
from __future__ import annotations

from numba import njit


@njit(cache=True, nogil=True)
def error_terms(u, N1, g, lam, out):
    """out = u / max(N1, lam g, 1e-300), all (m,) float64: each pixel's relMSE term at lambda,
    in one pass (numpy took three, with two temporaries, per bisection step: ~100 steps a job,
    0.2 s at 1024^2). The same IEEE operations as np.maximum and the division: the same bytes."""
    for q in range(u.shape[0]):
        d = max(max(N1[q], lam * g[q]), 1e-300)
        out[q] = u[q] / d
