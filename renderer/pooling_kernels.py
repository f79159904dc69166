"""Numba kernels of the window pooling (renderer.pooling): summed-area table and box sums, and
the window sums within a class of cells and the classes' dense ids (renderer.pilot.class_pooled_v0).

The same additions in the same order as the numpy passes they replace (cumsum down the columns,
then along the rows; corners combined as ((A - B) - C) + D), so the sums are bit for bit those
of numpy, in one pass each instead of ~8 over the image per window.
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def integral_image(values, width, height, out):
    """Summed-area table of the image `values` ((height * width,) float64, row-major) into
    out ((height + 1, width + 1) float64, row 0 and column 0 zero): out[i + 1, j + 1] = sum of
    values over rows <= i, columns <= j, as img.cumsum(axis=0).cumsum(axis=1)."""
    out[0, :] = 0.0
    out[:, 0] = 0.0
    if height == 0:
        return
    for j in range(width):
        out[1, j + 1] = values[j]
    for i in range(1, height):
        for j in range(width):
            out[i + 1, j + 1] = out[i, j + 1] + values[i * width + j]
    for i in range(1, height + 1):
        for j in range(1, width):
            out[i, j + 1] = out[i, j] + out[i, j + 1]


@njit(cache=True, nogil=True)
def box_sums(integral, ys, xs, k, out):
    """out[q] = sum of the image over the k x k window around pixel (ys[q], xs[q]) (int64 (n,)),
    clipped at the image's edges, from its summed-area table integral ((H + 1, W + 1))."""
    H, W = integral.shape[0] - 1, integral.shape[1] - 1
    h = k // 2
    for q in range(ys.shape[0]):
        y, x = ys[q], xs[q]
        y0, y1 = min(max(y - h, 0), H), min(max(y + h + 1, 0), H)
        x0, x1 = min(max(x - h, 0), W), min(max(x + h + 1, 0), W)
        out[q] = integral[y1, x1] - integral[y0, x1] - integral[y1, x0] + integral[y0, x0]


@njit(cache=True, nogil=True)
def box_sums_image(integral, k, out):
    """box_sums for every pixel of the image in row-major order (out (H * W,))."""
    H, W = integral.shape[0] - 1, integral.shape[1] - 1
    h = k // 2
    for y in range(H):
        y0, y1 = min(max(y - h, 0), H), min(max(y + h + 1, 0), H)
        for x in range(W):
            x0, x1 = min(max(x - h, 0), W), min(max(x + h + 1, 0), W)
            out[y * W + x] = integral[y1, x1] - integral[y0, x1] - integral[y1, x0] + integral[y0, x0]


@njit(cache=True, nogil=True)
def ratio_into(num, den, out):
    """out = num / den where den > 0, else 0 (all (n,) float64): renderer.pooling.ratio in one
    pass, where numpy's np.where form made three (and two temporaries)."""
    for q in range(num.shape[0]):
        d = den[q]
        out[q] = num[q] / d if d > 0.0 else 0.0


@njit(cache=True, nogil=True)
def shrink_image_into(num, den, table_num, table_den, k, img, k_img, lent_w, up, k_pix, lent_p, out, prior):
    """shrink_into for every pixel of the image in row-major order (its `in_order` case), the same
    operations on each pixel in the same order, so the same bits
    (tests/renderer/test_pilot.py::test_shrink_kernel_is_the_numpy_formula_bit_for_bit).

    Row by row in two passes: the window sums and the prior's numerator and denominator into a
    row's buffers, then the two divisions over the row. The one-pass loop's divisions waited on
    its clipped table reads; split so, the scheduling stage's ~15 calls on the sparse round's
    4096 cells take ~13 us each instead of ~25 (a micro-benchmark, /tmp, medians of 2000)."""
    H, W = table_num.shape[0] - 1, table_num.shape[1] - 1
    h = k // 2
    per_w, per_p = lent_w.shape[0] > 1, lent_p.shape[0] > 1
    lw, u, kk = lent_w[0], up[0], k_pix + lent_p[0]
    top, bottom = np.empty(W), np.empty(W)  # a row's prior numerator and denominator
    for y in range(H):
        y0, y1 = min(max(y - h, 0), H), min(max(y + h + 1, 0), H)
        n1, n0, d1, d0 = table_num[y1], table_num[y0], table_den[y1], table_den[y0]
        row = y * W
        for x in range(W):
            x0, x1 = min(max(x - h, 0), W), min(max(x + h + 1, 0), W)
            if per_w:
                lw, u = lent_w[row + x], up[row + x]
            top[x] = (n1[x1] - n0[x1] - n1[x0] + n0[x0]) + k_img * img + lw * u
            bottom[x] = (d1[x1] - d0[x1] - d1[x0] + d0[x0]) + k_img + lw
        for x in range(W):
            q = row + x
            d = bottom[x]
            pr = top[x] / d if d > 0.0 else 0.0
            prior[q] = pr
            if per_p:
                kk = k_pix + lent_p[q]
            d = den[q] + kk
            out[q] = (num[q] + kk * pr) / d if d > 0.0 else 0.0


@njit(cache=True, nogil=True)
def shrink_into(num, den, table_num, table_den, ys, xs, in_order, k, img, k_img, lent_w, up, k_pix, lent_p,
                out, prior):
    """renderer.pooling.Shrinker's last steps in one pass, the same operations in the same order:

        prior = ratio(num_w + k_img img + lent_w up, den_w + k_img + lent_w)
        out   = ratio(num + (k_pix + lent_p) prior, den + (k_pix + lent_p))

    num_w, den_w the k x k window sums from the tables (box_sums at (ys, xs), or box_sums_image
    where in_order: shrink_image_into); num, den, out, prior (n,) float64; lent_w, up, lent_p (n,)
    or (1,) (one value for every pixel: 0.0 where nothing is borrowed); img, k_img, k_pix scalars."""
    if in_order:
        shrink_image_into(num, den, table_num, table_den, k, img, k_img, lent_w, up, k_pix, lent_p, out, prior)
        return
    H, W = table_num.shape[0] - 1, table_num.shape[1] - 1
    h = k // 2
    n = num.shape[0]
    per_w, per_p = lent_w.shape[0] > 1, lent_p.shape[0] > 1
    for q in range(n):
        y, x = ys[q], xs[q]
        y0, y1 = min(max(y - h, 0), H), min(max(y + h + 1, 0), H)
        x0, x1 = min(max(x - h, 0), W), min(max(x + h + 1, 0), W)
        num_w = table_num[y1, x1] - table_num[y0, x1] - table_num[y1, x0] + table_num[y0, x0]
        den_w = table_den[y1, x1] - table_den[y0, x1] - table_den[y1, x0] + table_den[y0, x0]
        lw = lent_w[q] if per_w else lent_w[0]
        u = up[q] if per_w else up[0]
        d = den_w + k_img + lw
        pr = (num_w + k_img * img + lw * u) / d if d > 0.0 else 0.0
        prior[q] = pr
        kk = k_pix + (lent_p[q] if per_p else lent_p[0])
        d = den[q] + kk
        out[q] = (num[q] + kk * pr) / d if d > 0.0 else 0.0


@njit(cache=True, nogil=True)
def dense_ids(values, max_span, out):
    """np.unique(values, return_inverse=True)'s inverse into out ((n,) int64, each value's rank
    among the distinct values) and the number of distinct values, from a table over the values'
    range instead of a sort (np.unique: ~70 us of the sparse round's ~4 ms schedule at 4096
    cells; this ~5); -1, out untouched, where that range (the smallest value apart: any number of
    cells of it, renderer.pilot.PLAIN_CLASS being the int64 minimum) spans more than max_span."""
    n = values.shape[0]
    if n == 0:
        return 0
    least = values[0]
    for q in range(n):
        least = min(least, values[q])
    lo, hi = 0, -1  # the range of the values above the least
    for q in range(n):
        v = values[q]
        if v != least:
            if hi < lo:
                lo, hi = v, v
            else:
                lo, hi = min(lo, v), max(hi, v)
    if hi >= lo and (lo < 0 and hi > lo + max_span or lo >= 0 and hi - lo > max_span):
        return -1
    span = hi - lo + 1 if hi >= lo else 0
    rank = np.zeros(span, np.int64)
    for q in range(n):
        if values[q] != least:
            rank[values[q] - lo] = 1
    k = 1  # the least value's rank is 0
    for v in range(span):
        if rank[v]:
            rank[v] = k
            k += 1
    for q in range(n):
        out[q] = 0 if values[q] == least else rank[values[q] - lo]
    return k


@njit(cache=True, nogil=True)
def class_window_sums(values, classes, n_classes, half, width, height, out):
    """out[q, :] = sum of values[r, :] over the cells r of the (2 half[q] + 1)^2 window around
    cell q (clipped at the grid's edges) whose class is q's, classes[r] == classes[q]: a window
    pool that does not cross from one class into another (renderer.pilot's class-pooled V_0).
    values, out (n, k) float64; classes (n,) int64 in [0, n_classes); half (n,) int64; cells in
    row-major order of a width x height grid. One summed-area table per class over the class's
    bounding box, or, where that box is larger than the class's cells' windows together, a direct
    sum over each cell's window: so the cost is at most n x window^2, however many classes there
    are (a review: 5000 classes scattered over a 256^2 grid took 2.4 s in boxes alone, where the
    direct 17^2 windows take ~0.1 s)."""
    k = values.shape[1]
    n = width * height
    by0 = np.full(n_classes, height, np.int64)
    by1 = np.full(n_classes, -1, np.int64)
    bx0 = np.full(n_classes, width, np.int64)
    bx1 = np.full(n_classes, -1, np.int64)
    windows = np.zeros(n_classes, np.int64)  # the class's cells' window areas, summed
    for q in range(n):
        c = classes[q]
        y, x = q // width, q % width
        by0[c], by1[c] = min(by0[c], y), max(by1[c], y)
        bx0[c], bx1[c] = min(bx0[c], x), max(bx1[c], x)
        windows[c] += (2 * half[q] + 1) ** 2
    direct = np.zeros(n_classes, np.bool_)
    for c in range(n_classes):
        if by1[c] >= 0:
            direct[c] = (by1[c] - by0[c] + 1) * (bx1[c] - bx0[c] + 1) > windows[c]
    for q in range(n):
        c = classes[q]
        if not direct[c]:
            continue
        y, x, h = q // width, q % width, half[q]
        for j in range(k):
            out[q, j] = 0.0
        for yy in range(max(y - h, 0), min(y + h + 1, height)):
            for xx in range(max(x - h, 0), min(x + h + 1, width)):
                r = yy * width + xx
                if classes[r] == c:
                    for j in range(k):
                        out[q, j] += values[r, j]
    for c in range(n_classes):
        if by1[c] < 0 or direct[c]:
            continue
        y0, x0 = by0[c], bx0[c]
        bh, bw = by1[c] - y0 + 1, bx1[c] - x0 + 1
        sat = np.zeros((bh + 1, bw + 1, k))
        for yy in range(bh):
            for xx in range(bw):
                q = (y0 + yy) * width + x0 + xx
                own = classes[q] == c
                for j in range(k):
                    v = values[q, j] if own else 0.0
                    sat[yy + 1, xx + 1, j] = ((v + sat[yy, xx + 1, j]) + sat[yy + 1, xx, j]) - sat[yy, xx, j]
        for yy in range(bh):
            for xx in range(bw):
                q = (y0 + yy) * width + x0 + xx
                if classes[q] != c:
                    continue
                h = half[q]
                a0, a1 = max(yy - h, 0), min(yy + h + 1, bh)
                b0, b1 = max(xx - h, 0), min(xx + h + 1, bw)
                for j in range(k):
                    out[q, j] = ((sat[a1, b1, j] - sat[a0, b1, j]) - sat[a1, b0, j]) + sat[a0, b0, j]
