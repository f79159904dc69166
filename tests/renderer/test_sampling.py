"""Sampling maps: Heitz's triangle map covers the triangle uniformly."""
from __future__ import annotations

import numpy as np
from numba import njit

from renderer.sampling import triangle_point


@njit(cache=False)
def _points(u, v):
    out = np.empty((u.shape[0], 2))
    for i in range(u.shape[0]):
        out[i, 0], out[i, 1] = triangle_point(u[i], v[i])
    return out


def test_triangle_point_is_uniform():
    rng = np.random.default_rng(4)
    n = 1 << 20
    b = _points(rng.random(n), rng.random(n))
    assert b.min() >= 0.0 and (b[:, 0] + b[:, 1]).max() <= 1.0
    # moments of the uniform density on the triangle: E b1 = E b2 = 1/3, E b1^2 = 1/6, E b1 b2 = 1/12
    se = 0.3 / np.sqrt(n)
    for got, want in ((b[:, 0].mean(), 1 / 3), (b[:, 1].mean(), 1 / 3), ((b[:, 0] ** 2).mean(), 1 / 6),
                      ((b[:, 0] * b[:, 1]).mean(), 1 / 12)):
        assert abs(got - want) < 5 * se, (got, want)
    # and equal areas get equal counts: the four sub-triangles of the midpoint subdivision
    b0 = 1.0 - b[:, 0] - b[:, 1]
    cell = np.where(b[:, 0] > 0.5, 0, np.where(b[:, 1] > 0.5, 1, np.where(b0 > 0.5, 2, 3)))
    counts = np.bincount(cell, minlength=4)
    assert np.all(np.abs(counts - n / 4) < 5 * np.sqrt(n * 3 / 16)), counts
