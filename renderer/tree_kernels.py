"""Numba kernels of the backward pass: from leaf values up to each camera sample's estimate F.

A ray's value is Z = e + (1/r) * sum of its children's Z (method.md (d3)), computed level by level
from the deepest. On the way the pilot's per-intersection statistics (method.md (g)) are
accumulated per pixel slot, and at the top the camera samples' estimates go into the per-pixel
Welford accumulators.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from .rng import key_pair
from .shade_kernels import MAX_CHILDREN
from .strata import K_MODEL, cell_of_shaped, shape


@njit(cache=True, nogil=True)
def reduce_children(parent, z, n_parents):
    """Per parent: sum of the children's RGB values (n,3), and of their scalar (mean RGB) and its square."""
    csum = np.zeros((n_parents, 3))
    s1 = np.zeros(n_parents)
    s2 = np.zeros(n_parents)
    for c in range(parent.shape[0]):
        p = parent[c]
        zs = (z[c, 0] + z[c, 1] + z[c, 2]) / 3.0
        csum[p, 0] += z[c, 0]
        csum[p, 1] += z[c, 1]
        csum[p, 2] += z[c, 2]
        s1[p] += zs
        s2[p] += zs * zs
    return csum, s1, s2


@njit(cache=True, nogil=True)
def combine_level(e, K, r, csum):
    """Z = e + csum / r where the ray spawned children, else Z = e. Shapes (n,3), (n,), (n,), (n,3)."""
    z = e.copy()
    for k in range(e.shape[0]):
        if K[k] > 0:
            inv = 1.0 / r[k]
            z[k, 0] += csum[k, 0] * inv
            z[k, 1] += csum[k, 1] * inv
            z[k, 2] += csum[k, 2] * inv
    return z


@njit(cache=True, nogil=True)
def pilot_level(level, K, s1, s2, root, slot_of_root, s2_sum, h_sum, n_int):
    """Add the i-th intersections (i = level) made by level-(i-1) rays with K >= 2 children.

    S_u^2 = sample variance of the children's scalar values, Zbar_u their mean; adds S_u^2 to
    s2_sum[slot, i], Zbar_u^2 - S_u^2/m to h_sum[slot, i] and 1 to n_int[slot, i].
    """
    for k in range(K.shape[0]):
        m = K[k]
        if m < 2:
            continue
        zbar = s1[k] / m
        var = (s2[k] - m * zbar * zbar) / (m - 1)
        if var < 0.0:  # rounding only: the children's sum of squares is >= m zbar^2 exactly
            var = 0.0
        slot = slot_of_root[root[k]]
        s2_sum[slot, level] += var
        h_sum[slot, level] += zbar * zbar - var / m
        n_int[slot, level] += 1


@njit(cache=True, nogil=True)
def count_per_slot(root, slot_of_root, out, column, weight):
    """out[slot, column] += weight for every ray (root (n,) i32)."""
    for k in range(root.shape[0]):
        out[slot_of_root[root[k]], column] += weight


@njit(cache=True, nogil=True)
def count_shadow_rays(n_sh, owner, c_root, p_root, slot_of_root, out, column):
    """out[slot, column] += 1 for each of n_sh shadow rays, by its owner (shade_kernels' encoding:
    child row c >= 0 with root c_root[c], or -(k + 1) for the parent k with root p_root[k])."""
    for i in range(n_sh):
        c = owner[i]
        r = c_root[c] if c >= 0 else p_root[-c - 1]
        out[slot_of_root[r], column] += 1


@njit(cache=True, nogil=True)
def accumulate_samples(z0, slot_of_root, rays_of_root, odd_of_root, sum_rgb, sum2_rgb, count, mean, m2, rays,
                       odd_sum_rgb, odd_sum2_rgb, odd_count):
    """Welford update of the per-slot accumulators with the camera samples' estimates, in order.

    z0 (S,3) the estimates F, slot_of_root (S,), rays_of_root (S,) int64 rays each sample cast,
    odd_of_root (S,) bool: the sample's index is odd (its RGB sums go to the odd_* too).
    """
    for s in range(z0.shape[0]):
        slot = slot_of_root[s]
        f = (z0[s, 0] + z0[s, 1] + z0[s, 2]) / 3.0
        sum_rgb[slot, 0] += z0[s, 0]
        sum_rgb[slot, 1] += z0[s, 1]
        sum_rgb[slot, 2] += z0[s, 2]
        sum2_rgb[slot, 0] += z0[s, 0] * z0[s, 0]
        sum2_rgb[slot, 1] += z0[s, 1] * z0[s, 1]
        sum2_rgb[slot, 2] += z0[s, 2] * z0[s, 2]
        count[slot] += 1
        if odd_of_root[s]:
            for c in range(3):
                odd_sum_rgb[slot, c] += z0[s, c]
                odd_sum2_rgb[slot, c] += z0[s, c] * z0[s, c]
            odd_count[slot] += 1
        delta = f - mean[slot]
        mean[slot] += delta / count[slot]
        m2[slot] += delta * (f - mean[slot])
        rays[slot] += rays_of_root[s]


@njit(cache=True, nogil=True)
def strata_pairs(parent, keys, z, K, root, slot_of_root, pair_sum):
    """Add, per first intersection with K >= 2 independent children, the mean over its sibling
    pairs (a, b) of -(Z_a - Z_b)^2 (g_k(a, b) - 1) / 2 for every k = 2..K_MODEL into
    pair_sum[slot, k - 2]: an unbiased estimate of D(k) = Cov(Z_a, Z_b) of two of k stratified
    children (renderer.strata, renderer.variance.strata_reduction).

    g_k = k / (k - 1) where a and b lie in different cells of k (their directions' uniform pairs,
    DIM_SELF), else 0: the density of a stratified pair relative to an independent one.
    parent (c,) i32 each child's parent row (children parent-major), keys (c,) u64 the
    children's keys, z (c, 3) their values Z (RGB; the scalar is the mean), K (n,) i32 each
    parent's children, root (n,) i32 the parents' camera samples; pair_sum (slots, K_MODEL - 1).
    """
    c = 0
    nc = parent.shape[0]
    du = np.empty(MAX_CHILDREN)
    dv = np.empty(MAX_CHILDREN)
    zs = np.empty(MAX_CHILDREN)
    acc = np.empty(K_MODEL + 1)
    rows = np.empty(K_MODEL + 1, np.int64)
    qs = np.empty(K_MODEL + 1, np.int64)
    rems = np.empty(K_MODEL + 1, np.int64)
    for k in range(2, K_MODEL + 1):
        rows[k], qs[k], rems[k] = shape(k)
    while c < nc:
        p = parent[c]
        m = K[p]
        if m < 2 or m > MAX_CHILDREN:
            c += max(m, 1)
            continue
        for j in range(m):
            du[j], dv[j] = key_pair(keys[c + j])
            zs[j] = (z[c + j, 0] + z[c + j, 1] + z[c + j, 2]) / 3.0
        acc[:] = 0.0
        for a in range(m):
            for b in range(a + 1, m):
                # -(Z_a - Z_b)^2 / 2 in place of Z_a Z_b: the same expectation against g - 1 (the
                # squares' terms vanish, E[g | a] = 1), but its noise scales with the children's
                # spread, not with their squared mean (which swamped the signal on a sky)
                dz = zs[a] - zs[b]
                zz = -0.5 * dz * dz
                if zz == 0.0:
                    continue
                for k in range(2, K_MODEL + 1):
                    R, q, rem = rows[k], qs[k], rems[k]
                    if cell_of_shaped(k, R, q, rem, du[a], dv[a]) != cell_of_shaped(k, R, q, rem, du[b], dv[b]):
                        acc[k] += zz / (k - 1.0)  # g - 1 = 1 / (k - 1)
                    else:
                        acc[k] -= zz  # g - 1 = -1
        slot = slot_of_root[root[p]]
        pairs = m * (m - 1) / 2.0
        for k in range(2, K_MODEL + 1):
            pair_sum[slot, k - 2] += acc[k] / pairs
        c += m
