"""Stratified split children (renderer.strata): the cells, the pilot's estimator of what they
remove (renderer.tree_kernels.strata_pairs) and the variance model's term for it
(renderer.variance.strata_reduction), checked against the variance of stratified sums measured
on a synthetic integrand with a smooth part and an edge, as a split's children see them."""
from __future__ import annotations

import numpy as np
import pytest

from renderer.rng import key_pair
from renderer.strata import K_MODEL, cells_of, to_cells
from renderer.tree_kernels import strata_pairs
from renderer.variance import strata_reduction, variance


@pytest.mark.parametrize("K", list(range(1, 23)))
def test_the_cells_partition_the_square_into_equal_areas_and_invert(K):
    rng = np.random.default_rng(K)
    n = 100_000
    u, v = rng.random(n), rng.random(n)
    share = np.bincount(cells_of(K, u, v), minlength=K) / n
    assert share.size == K
    assert np.abs(share - 1.0 / K).max() < 5 * np.sqrt((1.0 / K) / n)
    j = rng.integers(0, K, n)
    a, b = to_cells(K, j, u, v)
    assert np.all((a >= 0) & (a < 1) & (b >= 0) & (b < 1))
    assert np.array_equal(cells_of(K, a, b), j)
    if K == 1:  # no split, no change: a render without splitting keeps its bytes
        assert np.array_equal(a, u) and np.array_equal(b, v)


def _f(du, dv, noise):
    """A child's value: smooth in its direction's pair, an edge in it (a silhouette), and noise
    the strata do not touch (its light sample), with a mean well away from 0 (the estimator must
    not depend on it)."""
    return 2.0 + np.sin(5 * du) * dv + 1.5 * (du + 0.7 * dv > 0.8) + 0.8 * (noise > 0.6)


def _stratified_sums(k: int, reps: int, rng) -> np.ndarray:
    """(reps,) sums of k children, one per direction cell, as renderer.shade_kernels draws a
    split's children."""
    j = np.tile(np.arange(k), reps)
    du, dv = to_cells(k, j, rng.random(j.size), rng.random(j.size))
    return _f(du, dv, rng.random(j.size)).reshape(reps, k).sum(axis=1)


def _pair_estimates(pairs: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """(D(k) estimates (K_MODEL - 1,) from `pairs` independent sibling pairs through the pilot's
    kernel, and their standard errors (K_MODEL - 1,)), each pair in its own slot."""
    keys = rng.integers(0, 2 ** 64, 2 * pairs, dtype=np.uint64)  # all 64 bits: both halves uniform
    du, dv = np.array([key_pair(k) for k in keys]).T
    z = np.repeat(_f(du, dv, rng.random(keys.size))[:, None], 3, axis=1)
    parent = np.repeat(np.arange(pairs, dtype=np.int32), 2)
    K = np.full(pairs, 2, np.int32)
    root = np.arange(pairs, dtype=np.int32)
    out = np.zeros((pairs, K_MODEL - 1))
    strata_pairs(parent, keys, z, K, root, root, out)
    return out.mean(axis=0), out.std(axis=0, ddof=1) / np.sqrt(pairs)


def test_the_pilot_pairs_predict_the_variance_of_stratified_children():
    """Var[sum of k stratified children] = k Var[Z] + k (k - 1) D(k), D(k) from independent
    pairs: within 3 standard errors for every k = 2..K_MODEL, and far from the independent
    children's k Var[Z] where the strata remove variance."""
    rng = np.random.default_rng(7)
    Z = _f(rng.random(400_000), rng.random(400_000), rng.random(400_000))
    var_z = Z.var(ddof=1)
    D, D_se = _pair_estimates(60_000, rng)
    reps = 20_000
    for k in range(2, K_MODEL + 1):
        s = _stratified_sums(k, reps, rng)
        measured = s.var(ddof=1)
        measured_se = measured * np.sqrt(2.0 / (reps - 1))
        predicted = k * var_z + k * (k - 1) * D[k - 2]
        predicted_se = k * (k - 1) * D_se[k - 2]
        z = (predicted - measured) / np.hypot(measured_se, predicted_se)
        assert abs(z) < 3.0, (k, predicted, measured, z)
        # the strata do remove variance here: the independent prediction is far off
        assert k * var_z > measured + 5 * measured_se, (k, k * var_z, measured)


def test_the_reduction_is_the_expected_k_b_over_r_and_nothing_without_a_split():
    V1 = np.array([1.0, 1.0, 1.0, 1.0, 2.0, 1.0])
    B = np.tile(0.1 * np.arange(2, K_MODEL + 1), (V1.size, 1))  # B(k) = k / 10
    r = np.array([2.0, 2.5, 0.7, 1.0, 1.4, 30.0])
    got = strata_reduction(B, r, V1)
    want = [2 * 0.2 / 2.0,
            (0.5 * 2 * 0.2 + 0.5 * 3 * 0.3) / 2.5,
            0.0,  # roulette: at most one child
            0.0,  # one child
            (0.4 * 2 * 0.2) / 1.4,  # K = 1 or 2
            (K_MODEL * 0.1) * 30.0 / 30.0]  # beyond K_MODEL: B(K_MODEL) per child
    np.testing.assert_allclose(got, want, rtol=1e-12)
    # clipped to [-V1 / (k - 1), V1]: never more than the level's own variance removed
    huge = strata_reduction(np.full((1, K_MODEL - 1), 50.0), np.array([3.0]), np.array([1.0]))
    assert huge[0] == pytest.approx(1.0)
    neg = strata_reduction(np.full((1, K_MODEL - 1), -50.0), np.array([2.0]), np.array([1.0]))
    assert neg[0] == pytest.approx(-1.0)


def test_variance_with_strata_lowers_only_the_first_level_term():
    rng = np.random.default_rng(3)
    n, L = 50, 2
    V0, Vs, Hs = rng.random(n), rng.random((n, L)), rng.random((n, L))
    p, r = rng.uniform(0.5, 1.0, (n, L)), rng.uniform(0.3, 6.0, (n, L))
    B = rng.uniform(0.0, 0.3, (n, K_MODEL - 1)) * Vs[:, :1]
    plain = variance(V0, Vs, Hs, p, r)
    strat = variance(V0, Vs, Hs, p, r, B)
    np.testing.assert_allclose(plain - strat, p[:, 0] * strata_reduction(B, r[:, 0], Vs[:, 0]) / r[:, 0],
                               rtol=1e-10, atol=1e-15)
    assert np.all(strat <= plain) and np.all(np.isfinite(strat))
