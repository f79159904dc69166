"""Predicted variance and expected cost of one camera sample, for given per-level rates.

The model is method.md (d3)/(e) in its per-surviving-ray ("starred") form, exact for what the tracer
does: at every i-th intersection it spawns K_i = floor(r_i) + Bernoulli(frac(r_i)) level-i rays and
weights their sum by 1/r_i (r_i < 1 is Russian roulette, floor = 0):

    Var[F](r) = V_0 + sum_{i=1}^{L} P_i (V_i* + kappa_i H*_{i-1}) / R_i
    kappa_i   = fr_i (1 - fr_i) / r_i,   fr_i = frac(r_i) (= r_i for r_i < 1, so kappa = 1 - q for RR)
    C(r)      = t_0 + sum_{i=1}^{L} t_i R_i P_i

With the first intersection's split children stratified (renderer.strata), V_1* - beta(r_1) takes
V_1*'s place, beta the between-cell variance the strata remove (strata_reduction).
    R_i = r_1 ... r_i,  P_i = p_1 ... p_i

Shapes: n pixels, L levels. V0 (n,); Vs, Hs, p, r (n, L) with column i-1 for level i; t (n, L+1) with
column 0 the camera ray. Variances are in squared pixel units (linear radiance of the scalar
mean(RGB)); costs in rays (t_i = rays per level-i ray, including its shadow ray and, at the deepest
level, the whole tail below it). Everything is float64.

`renderer.rates_kernel` evaluates the same formula per pixel inside the optimiser; the tests check
that both agree.
"""
from __future__ import annotations

import numpy as np

from renderer.variance_kernels import cost_into, variance_into


def running_product(x: np.ndarray) -> np.ndarray:
    """np.cumprod(x, axis=-1), the same products in the same order, one column at a time: numpy's
    cumprod along a short last axis (L = 1-3 levels) loops per row, ~15 ms per call at 1024^2."""
    x = np.asarray(x, dtype=np.float64)
    out = np.empty_like(x)
    if x.shape[-1]:
        out[..., 0] = x[..., 0]
        for i in range(1, x.shape[-1]):
            np.multiply(out[..., i - 1], x[..., i], out=out[..., i])
    return out


def split_fraction(r: np.ndarray) -> np.ndarray:
    """Fractional part that stochastic rounding randomises: frac(r) for r >= 1, r itself for r < 1."""
    r = np.asarray(r, dtype=np.float64)
    return np.where(r < 1.0, r, r - np.floor(r))


def kappa(r: np.ndarray) -> np.ndarray:
    """kappa = Var[K] / r for K = floor(r) + Bernoulli(frac(r)): fr (1 - fr) / r (dimensionless)."""
    r = np.asarray(r, dtype=np.float64)
    fr = split_fraction(r)
    return fr * (1.0 - fr) / r


def survival(p: np.ndarray) -> np.ndarray:
    """P_i = p_1 ... p_i, shape (n, L): probability that the i-th intersection exists."""
    return running_product(p)


def strata_reduction(B: np.ndarray, r1: np.ndarray, V1: np.ndarray) -> np.ndarray:
    """beta(r_1) = E_K[K B(K)] / r_1, (n,): what stratifying the first intersection's K children
    removes from V_1* (renderer.strata). B (n, K_MODEL - 1): the pilot's estimates of the
    between-cell variance B(k) of k = 2..K_MODEL cells (column k - 2), each clipped to
    [-V1 / (k - 1), V1]: B >= 0 in truth, but its unbiased estimate goes negative where the strata
    remove little (renderer.pilot), and the clip bounds that noise (beta >= -V1); B(0) = B(1) =
    0, and a split of more than K_MODEL children is credited with B(K_MODEL) (finer cells remove
    at least that much, so the prediction errs high). K = floor(r_1) + Bernoulli(frac(r_1))."""
    r1 = np.asarray(r1, np.float64)
    V1 = np.asarray(V1, np.float64)
    kmax = B.shape[1] + 1
    k_minus_1 = np.arange(1.0, kmax)
    B = np.clip(np.asarray(B, np.float64), -V1[:, None] / k_minus_1, V1[:, None])
    lo = np.floor(r1)
    fr = r1 - lo

    def kb(k):  # K B(K) for integer-valued k (n,)
        col = np.clip(k, 2, kmax).astype(np.int64) - 2
        b = np.take_along_axis(B, col[:, None], axis=1)[:, 0]
        return np.where(k >= 2, k * b, 0.0)

    with np.errstate(divide="ignore", invalid="ignore"):
        beta = ((1.0 - fr) * kb(lo) + fr * kb(lo + 1.0)) / r1
    return np.where(r1 >= 1.0, beta, 0.0)


def variance(V0: np.ndarray, Vs: np.ndarray, Hs: np.ndarray, p: np.ndarray,
             r: np.ndarray, B: np.ndarray | None = None) -> np.ndarray:
    """Var[F] of one camera sample at rates r, shape (n,) (squared pixel units); B (n, K_MODEL
    - 1): the first intersection's between-cell variances (strata_reduction) where its split
    children are stratified, None where they are independent."""
    arrays = [np.asarray(x, np.float64) for x in (V0, Vs, Hs, p, r)]
    n = arrays[0].shape[0] if arrays[0].ndim == 1 else -1
    if n >= 0 and all(a.shape == arrays[1].shape and a.ndim == 2 and a.shape[0] == n for a in arrays[1:]) and (
            B is None or (np.ndim(B) == 2 and np.shape(B)[0] == n and np.shape(B)[1] >= 1)):
        out = np.empty(n)
        variance_into(*(np.ascontiguousarray(a) for a in arrays),
                      np.ascontiguousarray(B if B is not None else np.zeros((0, 1)), np.float64),
                      B is not None and arrays[1].shape[1] > 0, out)
        return out
    return variance_numpy(V0, Vs, Hs, p, r, B)


def variance_numpy(V0: np.ndarray, Vs: np.ndarray, Hs: np.ndarray, p: np.ndarray,
                   r: np.ndarray, B: np.ndarray | None = None) -> np.ndarray:
    """variance in numpy passes, for any shapes that broadcast (renderer.variance_kernels runs
    the usual (n,) / (n, L) case in one pass, with the same bytes)."""
    r = np.asarray(r, dtype=np.float64)
    R = running_product(r)
    Vs = np.asarray(Vs, np.float64)
    if B is not None and Vs.shape[-1]:
        Vs = Vs.copy()
        Vs[:, 0] -= strata_reduction(B, r[:, 0], Vs[:, 0])
    terms = survival(p) * (Vs + kappa(r) * np.asarray(Hs, np.float64)) / R
    return np.asarray(V0, dtype=np.float64) + terms.sum(axis=-1)


def cost(t: np.ndarray, p: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Expected cost C of one camera sample at rates r, shape (n,) (units of t: rays)."""
    t, p, r = (np.asarray(x, np.float64) for x in (t, p, r))
    if r.ndim == 2 and p.shape == r.shape and t.shape == (r.shape[0], r.shape[1] + 1):
        out = np.empty(r.shape[0])
        cost_into(*(np.ascontiguousarray(x) for x in (t, p, r)), out)
        return out
    return cost_numpy(t, p, r)


def cost_numpy(t: np.ndarray, p: np.ndarray, r: np.ndarray) -> np.ndarray:
    """cost in numpy passes, for any shapes that broadcast (renderer.variance_kernels.cost_into
    runs the usual (n, L + 1) / (n, L) case in one pass, with the same bytes)."""
    t = np.asarray(t, dtype=np.float64)
    expected_rays = running_product(np.asarray(r, np.float64) * np.asarray(p, np.float64))
    return t[..., 0] + (t[..., 1:] * expected_rays).sum(axis=-1)
