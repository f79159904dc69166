"""Numba kernels of the window pooling (renderer.pooling): summed-area table and box sums.

The same additions in the same order as the numpy passes they replace (cumsum down the columns,
then along the rows; corners combined as ((A - B) - C) + D), so the sums are bit for bit those
of numpy, in one pass each instead of ~8 over the image per window.
"""
from __future__ import annotations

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
def shrink_into(num, den, table_num, table_den, ys, xs, in_order, k, img, k_img, lent_w, up, k_pix, lent_p,
                out, prior):
    """renderer.pooling.Shrinker's last steps in one pass, the same operations in the same order:

        prior = ratio(num_w + k_img img + lent_w up, den_w + k_img + lent_w)
        out   = ratio(num + (k_pix + lent_p) prior, den + (k_pix + lent_p))

    num_w, den_w the k x k window sums from the tables (box_sums at (ys, xs), or box_sums_image
    where in_order); num, den, out, prior (n,) float64; lent_w, up, lent_p (n,) or (1,) (one value
    for every pixel: 0.0 where nothing is borrowed); img, k_img, k_pix scalars."""
    H, W = table_num.shape[0] - 1, table_num.shape[1] - 1
    h = k // 2
    n = num.shape[0]
    per_w, per_p = lent_w.shape[0] > 1, lent_p.shape[0] > 1
    cy, cx = 0, 0  # (y, x) of row q in image order, stepped: a division per row cost ~half the pass
    for q in range(n):
        if in_order:
            y, x = cy, cx
            cx += 1
            if cx == W:
                cx, cy = 0, cy + 1
        else:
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
