"""Numba kernels of the exact merges of renderer.accum: Chan's formula and plain sums, per pixel.

Element for element the operations of the numpy expressions they replace, in the same order
(mean + delta nb / n; (m2_a + m2_b) + delta^2 na nb / n), so merged sums are bit for bit the
same; one pass over the task's pixels instead of ~20 gathers, scatters and temporaries.
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def merge_samples(idx, count, mean, m2, sum_rgb, sum2_rgb, rays, odd_sum_rgb, odd_sum2_rgb, odd_count,
                  o_count, o_mean, o_m2, o_sum_rgb, o_sum2_rgb, o_rays, o_odd_sum_rgb, o_odd_sum2_rgb,
                  o_odd_count):
    """Add the o_* accumulators (n rows) into rows idx (n,) of the others (no repeats in idx): every
    field of a renderer.accum.SampleSums in one pass (a task's merge was four kernel calls, ~20 us
    each at 128^2). False, with nothing changed, if an id is outside [0, rows)."""
    if not _in_range(idx, count.shape[0]):
        return False
    for i in range(idx.shape[0]):
        p = idx[i]
        na = float(count[p])
        nb = float(o_count[i])
        n = na + nb
        safe = n if n > 0 else 1.0
        delta = o_mean[i] - mean[p]
        new_mean = mean[p] + delta * nb / safe if n > 0 else 0.0
        m2[p] = m2[p] + o_m2[i] + delta * delta * na * nb / safe
        mean[p] = new_mean
        for c in range(o_sum_rgb.shape[1]):
            sum_rgb[p, c] += o_sum_rgb[i, c]
            sum2_rgb[p, c] += o_sum2_rgb[i, c]
            odd_sum_rgb[p, c] += o_odd_sum_rgb[i, c]
            odd_sum2_rgb[p, c] += o_odd_sum2_rgb[i, c]
        count[p] += o_count[i]
        rays[p] += o_rays[i]
        odd_count[p] += o_odd_count[i]
    return True


@njit(cache=True, nogil=True)
def merge_pilot(idx, s2_sum, h_sum, n_int, n_par, rays, pair_sum, o_s2_sum, o_h_sum, o_n_int, o_n_par, o_rays,
                o_pair_sum):
    """Add a renderer.accum.PilotSums' fields (n rows; L + 1 columns, pair_sum K_MODEL - 1) into
    rows idx (n,) of the others (no repeats in idx), in one pass; False, with nothing changed, if
    an id is outside [0, rows)."""
    if not _in_range(idx, s2_sum.shape[0]):
        return False
    # row i of the others into row idx[i]: add_tree_rows_at's loop, the same additions in order
    add_tree_rows_at(idx, np.arange(idx.shape[0]), o_s2_sum, o_h_sum, o_n_int, o_n_par, o_rays, o_pair_sum,
                     s2_sum, h_sum, n_int, n_par, rays, pair_sum)
    return True


@njit(cache=True, inline="always")
def _in_range(idx, rows):
    for i in range(idx.shape[0]):
        if idx[i] < 0 or idx[i] >= rows:
            return False
    return True


@njit(cache=True, inline="always")
def _np_maximum(a, b):
    """np.maximum's choice: a where a > b or a is NaN, else b (signed zeros and NaN as numpy)."""
    return a if (a > b or a != a) else b


@njit(cache=True, inline="always")
def _channel_variance(s, s2, c):
    """One channel of rgb_variance_into and of the relMSE kernels below: sums s, s2 of c samples
    (float) -> their unbiased variance, 0 where c < 2."""
    if c > 1.0:
        return _np_maximum(s2 - s * s / _np_maximum(c, 1.0), 0.0) / _np_maximum(c - 1.0, 1.0)
    return 0.0


@njit(cache=True, nogil=True)
def rgb_variance_into(sum_rgb, sum2_rgb, count, out):
    """out (n, 3) = renderer.accum.rgb_variance's numpy expression, element for element (a
    pixel's check at 1024^2 called it four times, 60 ms each as five whole-array passes)."""
    for i in range(count.shape[0]):
        c = float(count[i])
        for k in range(3):
            out[i, k] = _channel_variance(sum_rgb[i, k], sum2_rgb[i, k], c)


@njit(cache=True, nogil=True, error_model="numpy")  # x / 0 as numpy: inf or NaN, no exception
def relmse_per_sample_into(sum_rgb, sum2_rgb, count, value_rgb, eps, out):
    """out (n,) = mean_c var_c / (value_c^2 + eps): each pixel's relMSE per camera sample from its
    sums ((n, 3), (n, 3), (n,)) and values (n, 3), as numpy's np.mean(rgb_variance(...) /
    (value_rgb ** 2 + eps), axis=1) computes it (channels summed in order, then / 3), in one pass
    with no (n, 3) temporaries (at 1024^2 each is 25 MB, and the check made six)."""
    for i in range(count.shape[0]):
        out[i] = _relmse_of(sum_rgb, sum2_rgb, count, value_rgb, eps, i)


@njit(cache=True, inline="always")
def _relmse_of(sum_rgb, sum2_rgb, count, value_rgb, eps, i):
    """Pixel i's relMSE per camera sample, relmse_per_sample_into's figure."""
    c = float(count[i])
    acc = 0.0
    for k in range(3):
        v = value_rgb[i, k]
        term = _channel_variance(sum_rgb[i, k], sum2_rgb[i, k], c) / (v * v + eps)
        acc = term if k == 0 else acc + term
    return acc / 3.0


@njit(cache=True, inline="always")
def _pilot_row(i, j, rows, dense):
    """(row of pixel i in the pilot's sums or -1, the next j), for pixels i visited in ascending
    order: i itself where the pilot's sums are in image order (dense), else j where the j-th of
    their ascending pixel ids `rows` is i (the sparse round's compact sums)."""
    if dense:
        return i, j
    if j < rows.shape[0] and rows[j] == i:
        return j, j + 1
    return -1, j


@njit(cache=True, nogil=True)
def pixel_values_into(sum_rgb, count, pilot_sum_rgb, pilot_count, pilot_rows, dense, out):
    """out (n, 3) = renderer.verify.pixel_values' numpy expression, (pilot sums + final sums) /
    max(pilot count + final count, 1), element for element in one pass; the pilot's sums in image
    order (dense) or on the ascending pixels pilot_rows (others: a pilot of zeros)."""
    j = 0
    for i in range(count.shape[0]):
        q, j = _pilot_row(i, j, pilot_rows, dense)
        d = float(max((pilot_count[q] if q >= 0 else 0) + count[i], 1))
        for k in range(3):
            out[i, k] = ((pilot_sum_rgb[q, k] if q >= 0 else 0.0) + sum_rgb[i, k]) / d


@njit(cache=True, nogil=True, error_model="numpy")  # x / 0 as numpy: inf or NaN, no exception
def cross_relmse_into(sum_rgb, sum2_rgb, count, odd_sum_rgb, odd_sum2_rgb, odd_count, pilot_sum_rgb,
                      pilot_count, pilot_rows, dense, eps, min_half, cap, value_rgb, out):
    """renderer.reallocate.measured_relmse across a pixel's halves, in one pass: where both its
    halves (even and odd sample index) have min_half or more samples, out = min(mean_c of the two
    halves' variance over the other half's value (with the pilot's samples) squared + eps,
    averaged, cap x own), else own (n,), own the pixel's relMSE per sample over its values
    value_rgb (n, 3) (relmse_per_sample_into's, computed here: one pass, not two). The pilot's
    sums in image order (dense) or on the ascending pixels pilot_rows, as pixel_values_into.
    Returns how many pixels were measured across halves."""
    split = 0
    j = 0
    for i in range(count.shape[0]):
        q, j = _pilot_row(i, j, pilot_rows, dense)
        own = _relmse_of(sum_rgb, sum2_rgb, count, value_rgb, eps, i)
        n_o = odd_count[i]
        n_e = count[i] - n_o
        if n_e < min_half or n_o < min_half:
            out[i] = own
            continue
        split += 1
        pc = pilot_count[q] if q >= 0 else 0
        d_e = float(max(n_e + pc, 1))
        d_o = float(max(n_o + pc, 1))
        acc = 0.0
        for k in range(3):
            s_o, q_o = odd_sum_rgb[i, k], odd_sum2_rgb[i, k]
            s_e, q_e = sum_rgb[i, k] - s_o, sum2_rgb[i, k] - q_o
            ps = pilot_sum_rgb[q, k] if q >= 0 else 0.0
            v_e = (s_e + ps) / d_e
            v_o = (s_o + ps) / d_o
            term = 0.5 * (_channel_variance(s_e, q_e, float(n_e)) / (v_o * v_o + eps)
                          + _channel_variance(s_o, q_o, float(n_o)) / (v_e * v_e + eps))
            acc = term if k == 0 else acc + term
        m = acc / 3.0
        b = cap * own
        out[i] = m if (m < b or m != m) else b
    return split


@njit(cache=True, nogil=True)
def add_rows_at(owner, rows, into, other):
    """into[owner[i], :] += other[rows[i], :] for i in order (owner, rows (m,) int64, in range):
    rows gathered and added in one pass, no (m, k) copy of them."""
    for i in range(owner.shape[0]):
        p = owner[i]
        q = rows[i]
        for c in range(other.shape[1]):
            into[p, c] += other[q, c]


@njit(cache=True, nogil=True)
def add_tree_rows_at(owner, rows, s2, h, n_int, n_par, rays, pair, o_s2, o_h, o_int, o_par, o_rays, o_pair):
    """add_rows_at of every PilotSums array at once (s2, h, n_int, n_par, rays (m, L + 1); pair
    (m, K_MODEL - 1); into the o_* arrays of their dtypes): each o_x[owner[i]] += x[rows[i]] in
    the order of i, as add_rows_at adds it, so the same bytes; one pass over owner and rows
    instead of six calls (renderer.sparse_pilot.to_blocks: ~0.15 -> ~0.1 ms on the sparse round's
    8192 pixels)."""
    for i in range(owner.shape[0]):
        p = owner[i]
        q = rows[i]
        for c in range(s2.shape[1]):
            o_s2[p, c] += s2[q, c]
            o_h[p, c] += h[q, c]
            o_int[p, c] += n_int[q, c]
            o_par[p, c] += n_par[q, c]
            o_rays[p, c] += rays[q, c]
        for c in range(pair.shape[1]):
            o_pair[p, c] += pair[q, c]


@njit(cache=True, nogil=True)
def pool_blocks(owner, rows, count, mean, m2, rays, b_count, b_mean, b_m2, b_rays):
    """Pool pixels rows[i] into blocks owner[i] (both (m,) int64, in range, each block's pixels in
    order): b_count, b_rays summed, b_mean = sum n_p mean_p / max(sum n_p, 1), b_m2 = sum (M2_p +
    n_p (mean_p - b_mean)^2), the parallel formula; the b_* arrays zeroed by the caller. The
    operations of renderer.sparse_pilot.to_blocks' numpy passes, in their order."""
    s = np.zeros(b_mean.shape[0])
    for i in range(owner.shape[0]):
        o = owner[i]
        q = rows[i]
        b_count[o] += count[q]
        s[o] += float(count[q]) * mean[q]
        b_rays[o] += rays[q]
    for o in range(b_mean.shape[0]):
        b_mean[o] = s[o] / float(max(b_count[o], 1))
    for i in range(owner.shape[0]):
        o = owner[i]
        q = rows[i]
        d = mean[q] - b_mean[o]
        b_m2[o] += m2[q] + float(count[q]) * (d * d)


@njit(cache=True, nogil=True, error_model="numpy")  # x / 0 as numpy: inf or NaN, no exception
def outputs_into(sum_rgb, count, m2, var_pixel, N, image, measured, predicted):
    """A job's image and error maps from its merged sums, pixel by pixel, as renderer.job.assemble's
    numpy expressions compute them (each ~5 whole-image passes, 0.36 ms of a 22 ms job at 128^2):
    image (n, 3) = sum / count (0 where count is 0); measured (n,) = sqrt(variance / max(count,
    1)), variance = M2 / (count - 1) (0 below 2 samples); predicted (n,) = sqrt(var_pixel N /
    count), var_pixel where count is 0 (renderer.job.predicted_stderr). count, N int64."""
    for i in range(count.shape[0]):
        c = count[i]
        d = float(max(c, 1))
        for k in range(3):
            image[i, k] = sum_rgb[i, k] / d if c > 0 else 0.0
        v = m2[i] / float(max(c - 1, 1)) if c > 1 else 0.0
        measured[i] = np.sqrt(v / d)
        predicted[i] = np.sqrt(var_pixel[i] * N[i] / float(c) if c > 0 else var_pixel[i])


@njit(cache=True, nogil=True)
def kish_into(count, mean, m2, out):
    """renderer.pooling.kish_hits' numpy expression pixel by pixel, the same operations in the
    same order: s1 = mean c, s2 = m2 + c mean^2 (mean^2 as numpy's x ** 2: x x), out = s1^2 / s2
    where s2 > 0, else 0 (c = count as float64; count int64, the rest float64 (n,))."""
    for i in range(count.shape[0]):
        c = float(count[i])
        s1 = mean[i] * c
        s2 = m2[i] + c * (mean[i] * mean[i])
        out[i] = (s1 * s1) / s2 if s2 > 0.0 else 0.0


@njit(cache=True, nogil=True, error_model="numpy")
def upper_bound_into(count, mean, m2, z, out):
    """renderer.pilot.own_upper_bound's numpy expression pixel by pixel, the same operations in
    the same order: mean + z sqrt(var / max(count, 1)) where count >= 2 and mean > 0, else inf;
    var = m2 / max(count - 1, 1) where count > 1, else 0 (SampleSums.variance)."""
    for i in range(count.shape[0]):
        c = count[i]
        var = m2[i] / float(max(c - 1, 1)) if c > 1 else 0.0
        se = np.sqrt(var / float(max(c, 1)))
        out[i] = mean[i] + z * se if (c >= 2 and mean[i] > 0.0) else np.inf
