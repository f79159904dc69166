"""Numba kernel of the rate optimiser's strata step: r_1 raised for stratified children.

`renderer.rates_kernel` minimises Var[F] * C for independent children, in closed form. The
tracer stratifies the first intersection's split children (renderer.strata), which removes
P_1 beta(r_1) / r_1 from Var[F] (renderer.variance.strata_reduction), and removes more the more
children there are: so the efficient r_1 moves up. With every rate but r_1 fixed,

    Var(r) = A + B / r + D fr (1 - fr) / r^2 - P_1 E_K[K B(K)] / r^2,    C(r) = a + b r

(A, B, D, a, b as in rates_kernel's coordinate step for level 1; K = floor(r) + Bernoulli(fr);
B(K) clipped as the variance kernel clips it: renderer.variance_kernels.clipped_b). E_K[K B(K)]
is linear in r between integers, so Var is smooth between them and its kinks sit at the
integers. The step evaluates Q = Var C at every integer from the independent optimum r_0 up to
K_MODEL, then on a grid of STEPS points per unit across the two integer intervals beside the
best, and keeps r_0 where nothing is better.

Two limits, both for the estimates' sake (renderer.rates.strata_choice says what B it is given):
  - only up from r_0: B >= 0 in truth, so a negative estimate is noise, and a step down on it
    chose fewer children where the pilot's pairs happened to disagree (the low mountain's median
    r_1 4 -> 3 with per-pixel estimates);
  - at most K_MODEL children: beyond it B(K) is the pilot's B(K_MODEL), a floor, and the
    prediction there errs high on purpose, which a search should not chase.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from .rates_kernel import _rounding_term
from .variance_kernels import clipped_b

STEPS = 4  # grid points per unit of r_1 in the intervals beside the best integer


@njit(cache=True, inline="always")
def _objective(A, B, D, a, b, P1, cb, x):
    """Var * C at r_1 = x <= K_MODEL (module docstring; below 1 the roulette branch, fr = x, kb
    = 0); cb[k] = clipped_b(B(k), V1, k) for k = 0 .. K_MODEL + 1, made once per pixel instead of
    twice an evaluation (each a division; the step on the low mountain's 4096 blocks 0.40 -> 0.33
    ms)."""
    n = math.floor(x)
    fr = x - n
    kb = (1.0 - fr) * n * cb[n] + fr * (n + 1.0) * cb[n + 1]
    var = A + B / x + D * _rounding_term(x) - P1 * kb / (x * x)
    return var * (a + b * x)


@njit(cache=True, inline="always")
def _first_rate(V0, Vs, Hs, P, t, Bk, r, r_max, cap, cb):
    """The strata's r_1 for one pixel (r (L,) its rates, r_1 the independent optimum; P survival;
    cb (K_MODEL + 2,) scratch)."""
    L = r.size
    r0 = r[0]
    km = Bk.size + 1
    if r0 >= km:
        return r0
    A, a = V0, t[0]
    B, b = P[0] * Vs[0], t[1] * P[0]
    R_after = 1.0
    for i in range(1, L):
        R_after *= r[i]
        B += P[i] * (Vs[i] + _rounding_term(r[i]) * r[i] * Hs[i]) / R_after
        b += t[i + 1] * P[i] * R_after
    D = P[0] * Hs[0]
    if B + D <= 0.0 or b <= 0.0 or cap <= a:
        return r0
    hi = min(r_max, (cap - a) / b, float(km))
    if hi <= max(r0, 1.0):
        return r0
    P1, V1 = P[0], Vs[0]
    for k in range(cb.size):
        cb[k] = clipped_b(Bk, V1, float(k))
    best_r = r0
    best_q = _objective(A, B, D, a, b, P1, cb, r0)  # (a roulette r_0: kb = 0 there)
    for n in range(max(1, int(math.ceil(r0))), int(math.floor(hi)) + 1):
        q = _objective(A, B, D, a, b, P1, cb, float(n))
        if q < best_q:
            best_q, best_r = q, float(n)
    if best_r >= 1.0:  # fractional rates beside the best integer, above r_0
        n0 = math.floor(best_r)
        for s in range(1, 2 * STEPS):
            x = n0 - 1.0 + s / STEPS
            if x < max(1.0, r0) or x > hi:
                continue
            q = _objective(A, B, D, a, b, P1, cb, x)
            if q < best_q:
                best_q, best_r = q, x
    return best_r


@njit(cache=True, nogil=True)
def strata_first_rates(V0, Vs, Hs, P, t, Bk, r_max, cap, rates):
    """r_1 of every pixel raised for stratified children (module docstring), in place on rates
    (n, L); Bk (n, K_MODEL - 1) the pixels' B(k) (float64). The breadth cap C <= cap holds."""
    cb = np.empty(Bk.shape[1] + 3)
    for j in range(V0.size):
        rates[j, 0] = _first_rate(V0[j], Vs[j], Hs[j], P[j], t[j], Bk[j], rates[j], r_max, cap, cb)


@njit(cache=True, nogil=True)
def outer_into(v, w, out):
    """out[i, c] = v[i] * w[c] (v (n,), w (k,), out (n, k) float64): numpy's v[:, None] * w[None, :]."""
    for i in range(v.shape[0]):
        for c in range(w.shape[0]):
            out[i, c] = v[i] * w[c]
