"""renderer.accum's per-channel variance in numba gives the bytes of the numpy expression it
replaced, signed zeros, infinities and NaN included."""
from __future__ import annotations

import numpy as np
import pytest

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


def _random_sums(rng, n):
    """SampleSums of n pixels with 0-40 samples each, some odd-index ones."""
    sums = SampleSums.zeros(n)
    sums.count[:] = rng.integers(0, 40, n)
    sums.sum_rgb[:] = rng.lognormal(0.0, 2.0, (n, 3)) * sums.count[:, None]
    sums.sum2_rgb[:] = sums.sum_rgb ** 2 / np.maximum(sums.count, 1)[:, None] * rng.uniform(0.5, 3.0, (n, 3))
    sums.odd_count[:] = sums.count // 2
    sums.odd_sum_rgb[:] = sums.sum_rgb * rng.uniform(0.0, 1.0, (n, 3))
    sums.odd_sum2_rgb[:] = sums.sum2_rgb * rng.uniform(0.0, 1.0, (n, 3))
    return sums


def test_the_relmse_per_sample_kernel_is_the_numpy_expression_byte_for_byte():
    from renderer.accum import relmse_per_sample

    rng = np.random.default_rng(1)
    sums = _random_sums(rng, 20000)
    value = rng.lognormal(0.0, 2.0, (20000, 3))
    value[:5] = [[0.0, 0.0, 0.0], [1e-200, 1.0, 1e200], [-0.0, 2.0, 3.0], [1.0, 1.0, 1.0], [1e-3, 1e-3, 1e-3]]
    for eps in (1e-3, 0.0):
        with np.errstate(all="ignore"):
            want = np.mean(sums.variance_rgb() / (value ** 2 + eps), axis=1)
        assert relmse_per_sample(sums, value, eps).tobytes() == want.tobytes()


def test_the_cross_halves_kernel_is_the_numpy_expression_byte_for_byte():
    """reallocate.measured_relmse's kernel against the numpy passes it replaced."""
    from renderer.reallocate import CROSS_CAP, MIN_HALF, measured_relmse

    rng = np.random.default_rng(2)
    final, pilot = _random_sums(rng, 20000), _random_sums(rng, 20000)
    pilot.count[:100] = 0
    value = rng.lognormal(0.0, 2.0, (20000, 3))
    eps = 1e-3
    own = np.mean(final.variance_rgb() / (value ** 2 + eps), axis=1)
    (s_e, q_e, n_e), (s_o, q_o, n_o) = final.halves()
    split = (n_e >= MIN_HALF) & (n_o >= MIN_HALF)
    assert 0 < split.sum() < split.size

    def half_value(s, n):
        return (s + pilot.sum_rgb) / np.maximum(n + pilot.count, 1).astype(np.float64)[:, None]

    cross = 0.5 * (rgb_variance(s_e, q_e, n_e) / (half_value(s_o, n_o) ** 2 + eps)
                   + rgb_variance(s_o, q_o, n_o) / (half_value(s_e, n_e) ** 2 + eps))
    want = np.where(split, np.minimum(np.mean(cross, axis=1), CROSS_CAP * own), own)
    assert measured_relmse(final, pilot, value, eps).tobytes() == want.tobytes()


def _compact(pilot, pixels):
    """pilot's rows at pixels (ascending) alone, as the sparse round's compact sums hold them."""
    out = SampleSums.zeros(pixels.size)
    for name in ("count", "mean", "m2", "sum_rgb", "sum2_rgb", "rays", "odd_sum_rgb", "odd_sum2_rgb", "odd_count"):
        getattr(out, name)[:] = getattr(pilot, name)[pixels]
    return out


def test_pixel_values_are_the_numpy_expression_with_the_pilot_in_image_order_or_compact():
    """renderer.verify.pixel_values' kernel against the numpy expression it replaced, and a
    compact pilot (rows of some pixels only) against the image-order pilot that is zero
    elsewhere: the same bytes; so measured_relmse with a compact pilot."""
    from renderer.reallocate import measured_relmse
    from renderer.verify import pixel_values

    rng = np.random.default_rng(3)
    n = 20000
    final, pilot = _random_sums(rng, n), _random_sums(rng, n)
    final.count[:50] = 0
    final.sum_rgb[:50] = 0.0
    want = (pilot.sum_rgb + final.sum_rgb) / np.maximum(pilot.count + final.count, 1).astype(np.float64)[:, None]
    assert pixel_values(pilot, final).tobytes() == want.tobytes()
    pixels = np.sort(rng.choice(n, n // 7, replace=False))
    pixels[0] = 0  # the first and the last pixel among them
    pixels[-1] = n - 1
    pixels = np.unique(pixels)
    sparse = SampleSums.zeros(n)
    sparse.count[pixels], sparse.sum_rgb[pixels] = pilot.count[pixels], pilot.sum_rgb[pixels]
    compact = _compact(pilot, pixels)
    assert pixel_values(compact, final, pixels).tobytes() == pixel_values(sparse, final).tobytes()
    value = pixel_values(sparse, final)
    assert (measured_relmse(final, compact, value, 1e-3, pixels).tobytes()
            == measured_relmse(final, sparse, value, 1e-3).tobytes())
    with pytest.raises(ValueError, match="do not match"):  # a compact pilot read as image order
        pixel_values(compact, final)
    with pytest.raises(ValueError, match="do not match"):
        pixel_values(compact, final, pixels[:-1])


def test_the_merge_kernels_give_the_numpy_merges_bytes():
    """SampleSums and PilotSums merged by their kernels (ids an int array) and by the numpy
    arithmetic they replace (ids a list, which the kernels do not take): the same bytes."""
    from renderer.accum import PilotSums

    rng = np.random.default_rng(3)
    n, m = 500, 200
    idx = rng.permutation(n)[:m]
    parts = [_random_sums(rng, m) for _ in range(2)]
    for p in parts:
        p.mean[:] = rng.normal(1.0, 2.0, m)
        p.m2[:] = rng.exponential(1.0, m)
        p.rays[:] = rng.integers(0, 50, m)
    trees = [PilotSums.zeros(m, 2) for _ in range(2)]
    for t in trees:
        for f in ("s2_sum", "h_sum"):
            getattr(t, f)[:] = rng.exponential(1.0, (m, 3))
        for f in ("n_int", "n_par", "rays"):
            getattr(t, f)[:] = rng.integers(0, 9, (m, 3))
    merged = []
    for ids in (idx, list(idx)):
        s, t = SampleSums.zeros(n), PilotSums.zeros(n, 2)
        for part, tree in zip(parts, trees):
            s.merge_into(ids, part)
            t.merge_into(ids, tree)
        merged.append((s, t))
    (a, ta), (b, tb) = merged
    for f in ("count", "mean", "m2", "sum_rgb", "sum2_rgb", "rays", "odd_sum_rgb", "odd_sum2_rgb", "odd_count"):
        assert getattr(a, f).tobytes() == getattr(b, f).tobytes(), f
    for f in ("s2_sum", "h_sum", "n_int", "n_par", "rays"):
        assert getattr(ta, f).tobytes() == getattr(tb, f).tobytes(), f
    assert a.count.sum() == parts[0].count.sum() + parts[1].count.sum()
