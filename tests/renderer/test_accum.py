"""renderer.accum's per-channel variance in numba gives the bytes of the numpy expression it
replaced, signed zeros, infinities and NaN included."""
from __future__ import annotations

import numpy as np

from renderer.accum import SampleSums, rgb_variance


def numpy_rgb_variance(sum_rgb, sum2_rgb, count):
    c = count.astype(np.float64)[:, None]
    m2 = np.maximum(sum2_rgb - sum_rgb ** 2 / np.maximum(c, 1.0), 0.0)
    return np.where(c > 1, m2 / np.maximum(c - 1.0, 1.0), 0.0)


def test_rgb_variance_is_the_numpy_expression_byte_for_byte():
    rng = np.random.default_rng(0)
    n = 5000
    count = rng.integers(0, 40, n)
    s = rng.exponential(1.0, (n, 3)) * count[:, None]
    s2 = s * s / np.maximum(count, 1)[:, None] * rng.uniform(0.5, 3.0, (n, 3))
    odd = [[1e308, 0.0, -3.0], [np.inf, 1.0, 2.0], [0.0, -0.0, np.nan], [1e-300, 5e-324, 1.0], [3.0, 3.0, 3.0],
           [-0.0, 0.0, 0.0]]
    s[:6], s2[:6] = odd, [[0.0, -0.0, 1.0], [1.0, np.inf, 2.0], [np.nan, 0.0, 0.0], [0.0, 0.0, 0.0],
                          [9.0 / 7.0, 0.0, -1.0], [-0.0, -0.0, 0.0]]
    count[:6] = [2, 3, 4, 0, 7, 5]
    with np.errstate(all="ignore"):
        want = numpy_rgb_variance(s, s2, count)
        for dtype in (np.int64, np.int32):
            got = rgb_variance(s, s2, count.astype(dtype))
            assert got.tobytes() == want.tobytes()


def test_variance_rgb_of_samples():
    x = np.array([[1.0, 2.0, 3.0], [3.0, 2.0, 5.0], [2.0, 2.0, 4.0]])
    sums = SampleSums.zeros(1)
    sums.sum_rgb[0], sums.sum2_rgb[0], sums.count[0] = x.sum(axis=0), (x * x).sum(axis=0), 3
    np.testing.assert_allclose(sums.variance_rgb()[0], x.var(axis=0, ddof=1))
