"""What a render task returns, and how results merge exactly.

A task renders, for each of its n pixels, the camera samples [start, start + count) of that pixel.
Per pixel it returns float64 sums that merge by addition (sums) and by Chan's formula (the scalar's
mean and M2), so tiles and sample ranges combine into the same numbers whatever machine rendered
them. The merge order is canonical (the caller sorts by pixel and sample start), so a farm render is
bit-identical to a local one.

The scalar quantity of the error metric is the mean of the RGB channels (the paper's choice: the
mean over the spectrum), in linear radiance units.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .accum_kernels import merge_pilot, merge_samples, relmse_per_sample_into, rgb_variance_into
from .strata import K_MODEL


@dataclass
class SampleSums:
    """Per-pixel accumulators, shapes (n,) or (n, 3), all float64 / int64.

    sum_rgb (n, 3): sum of the RGB estimates F of the camera samples
    sum2_rgb (n, 3): sum of their squares, per channel (the project's relMSE is per channel, and
                  the verification round measures it; float64 sums: a pixel's variance would have
                  to be ~1e-12 of its mean squared before the subtraction loses it)
    count   (n,)  : camera samples
    mean    (n,)  : mean of the scalar estimate f = mean(F_rgb) (Welford)
    m2      (n,)  : sum of squared deviations of the scalar from its mean (Welford)
    rays    (n,)  : rays cast (camera, continuation and shadow rays)
    odd_sum_rgb, odd_sum2_rgb (n, 3), odd_count (n,): sum_rgb, sum2_rgb and count of the samples
                  with an odd sample index alone (the even ones are the rest): two independent
                  halves of a pixel's samples, whatever tasks rendered them (`halves`)
    """

    sum_rgb: np.ndarray
    sum2_rgb: np.ndarray
    count: np.ndarray
    mean: np.ndarray
    m2: np.ndarray
    rays: np.ndarray
    odd_sum_rgb: np.ndarray
    odd_sum2_rgb: np.ndarray
    odd_count: np.ndarray

    @classmethod
    def zeros(cls, n: int) -> "SampleSums":
        return cls(
            sum_rgb=np.zeros((n, 3)),
            sum2_rgb=np.zeros((n, 3)),
            count=np.zeros(n, np.int64),
            mean=np.zeros(n),
            m2=np.zeros(n),
            rays=np.zeros(n, np.int64),
            odd_sum_rgb=np.zeros((n, 3)),
            odd_sum2_rgb=np.zeros((n, 3)),
            odd_count=np.zeros(n, np.int64),
        )

    def halves(self) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """((sum_rgb, sum2_rgb, count) of the even-index samples, the same of the odd ones):
        independent halves, for a pixel's variance measured on one and its value on the other
        (renderer.reallocate)."""
        odd = (self.odd_sum_rgb, self.odd_sum2_rgb, self.odd_count)
        return (self.sum_rgb - odd[0], self.sum2_rgb - odd[1], self.count - odd[2]), odd

    def merge_into(self, idx: np.ndarray, other: "SampleSums") -> None:
        """Add `other` (pixels idx of self, no repeats in idx) into self, Chan's parallel formula."""
        if _kernel_ready(idx, self, other, _SAMPLE_DTYPES) and merge_samples(
                idx, *(getattr(self, f) for f in _SAMPLE_DTYPES), *(getattr(other, f) for f in _SAMPLE_DTYPES)):
            return
        # the same arithmetic in numpy, for accumulators of other dtypes or shapes
        na = self.count[idx].astype(np.float64)
        nb = other.count.astype(np.float64)
        n = na + nb
        safe = np.where(n > 0, n, 1.0)
        delta = other.mean - self.mean[idx]
        self.mean[idx] = np.where(n > 0, self.mean[idx] + delta * nb / safe, 0.0)
        self.m2[idx] = self.m2[idx] + other.m2 + delta * delta * na * nb / safe
        self.sum_rgb[idx] += other.sum_rgb
        self.sum2_rgb[idx] += other.sum2_rgb
        self.count[idx] += other.count
        self.rays[idx] += other.rays
        self.odd_sum_rgb[idx] += other.odd_sum_rgb
        self.odd_sum2_rgb[idx] += other.odd_sum2_rgb
        self.odd_count[idx] += other.odd_count

    def image(self) -> np.ndarray:
        """(n, 3) pixel means; 0 where no sample was taken."""
        c = np.maximum(self.count, 1)[:, None]
        return np.where(self.count[:, None] > 0, self.sum_rgb / c, 0.0)

    def variance(self) -> np.ndarray:
        """(n,) unbiased sample variance of one camera sample's scalar; 0 where count < 2."""
        c = self.count
        return np.where(c > 1, self.m2 / np.maximum(c - 1, 1), 0.0)

    def variance_rgb(self) -> np.ndarray:
        """(n, 3) unbiased sample variance of one camera sample, per channel; 0 where count < 2."""
        return rgb_variance(self.sum_rgb, self.sum2_rgb, self.count)


def rgb_variance(sum_rgb: np.ndarray, sum2_rgb: np.ndarray, count: np.ndarray) -> np.ndarray:
    """(n, 3) unbiased per-channel sample variance of one camera sample from its sums ((n, 3),
    (n, 3), (n,)), 0 where count < 2: of all a pixel's samples, or of one of SampleSums.halves."""
    out = np.empty((count.shape[0], 3))
    rgb_variance_into(np.ascontiguousarray(sum_rgb, np.float64), np.ascontiguousarray(sum2_rgb, np.float64),
                      np.ascontiguousarray(count), out)
    return out


def pilot_arguments(pilot: "SampleSums", pixels: np.ndarray | None, n_pixels: int) -> tuple:
    """(sum_rgb, count, rows, dense): the pilot's values as accum_kernels' pixel_values_into and
    cross_relmse_into take them, for an image of n_pixels. pixels: the ascending pixel ids its
    rows hold (the sparse round's compact sums, renderer.sparse_pilot.is_compact), or None for
    image order. Checked here: the kernels read the rows unchecked."""
    dense = pixels is None
    rows = np.zeros(0, np.int64) if dense else np.ascontiguousarray(pixels, np.int64)
    if (pilot.count.shape[0] != (n_pixels if dense else rows.shape[0])
            or (rows.size and (rows[0] < 0 or rows[-1] >= n_pixels))):
        raise ValueError("the pilot's sums do not match the image's pixels")
    return (np.ascontiguousarray(pilot.sum_rgb, np.float64), np.ascontiguousarray(pilot.count, np.int64),
            rows, dense)


def relmse_per_sample(sums: "SampleSums", value_rgb: np.ndarray, eps: float) -> np.ndarray:
    """(n,) each pixel's relative MSE per camera sample, mean_c s_c^2 / (value_c^2 + eps), s_c^2
    its per-channel sample variance (rgb_variance) and value_rgb (n, 3) the values it is relative
    to; one pass (accum_kernels.relmse_per_sample_into, the numpy expression's bytes)."""
    out = np.empty(sums.count.shape[0])
    relmse_per_sample_into(np.ascontiguousarray(sums.sum_rgb, np.float64),
                           np.ascontiguousarray(sums.sum2_rgb, np.float64), np.ascontiguousarray(sums.count),
                           np.ascontiguousarray(value_rgb, np.float64), float(eps), out)
    return out


@dataclass
class PilotSums:
    """Per-pixel, per-level sums of the pilot ray tree (method.md section (g)), shapes (n, L+1).

    Column i (0 <= i <= L) describes level i. For i >= 1, over the i-th intersections u of the
    pixel (each spawned m_i >= 2 children with scalar values Z_1..Z_m):
      s2_sum[:, i]  sum_u S_u^2                       S_u^2 = sample variance of the children
      h_sum[:, i]   sum_u (Zbar_u^2 - S_u^2 / m_i)    unbiased per-intersection estimate of h^2
      n_int[:, i]   number of i-th intersections that spawned children
      n_par[:, i]   number of level-(i-1) rays (the parents: p_i = n_int / n_par)
      rays[:, i]    rays cast at level i (continuation + shadow rays), for the cost model
    pair_sum (n, K_MODEL - 1): over the first intersections u, column k - 2 sums u's mean over its
      sibling pairs of -(Z_a - Z_b)^2 (g_k - 1) / 2, whose mean estimates the covariance D(k) of
      two of k stratified children (renderer.strata; renderer.tree_kernels.strata_pairs)
    Column 0: rays[:, 0] = camera rays; the other level-0 entries are unused (S_0 comes from the
    camera samples' own Welford accumulators in SampleSums).
    """

    s2_sum: np.ndarray
    h_sum: np.ndarray
    n_int: np.ndarray
    n_par: np.ndarray
    rays: np.ndarray
    pair_sum: np.ndarray

    @classmethod
    def zeros(cls, n: int, levels: int) -> "PilotSums":
        shape = (n, levels + 1)
        return cls(
            s2_sum=np.zeros(shape),
            h_sum=np.zeros(shape),
            n_int=np.zeros(shape, np.int64),
            n_par=np.zeros(shape, np.int64),
            rays=np.zeros(shape, np.int64),
            pair_sum=np.zeros((n, K_MODEL - 1)),
        )

    @property
    def levels(self) -> int:
        return self.s2_sum.shape[1] - 1

    def merge_into(self, idx: np.ndarray, other: "PilotSums") -> None:
        """Add `other` (pixels idx of self, no repeats in idx) into self."""
        if _kernel_ready(idx, self, other, _PILOT_DTYPES) and merge_pilot(
                idx, *(getattr(self, f) for f in _PILOT_DTYPES), *(getattr(other, f) for f in _PILOT_DTYPES)):
            return
        for name in _PILOT_DTYPES:  # the kernel refused (an id out of range) before changing any
            getattr(self, name)[idx] += getattr(other, name)


_SAMPLE_DTYPES = {"count": np.int64, "mean": np.float64, "m2": np.float64, "sum_rgb": np.float64,
                  "sum2_rgb": np.float64, "rays": np.int64, "odd_sum_rgb": np.float64, "odd_sum2_rgb": np.float64,
                  "odd_count": np.int64}  # in merge_samples' argument order
_PILOT_DTYPES = {"s2_sum": np.float64, "h_sum": np.float64, "n_int": np.int64, "n_par": np.int64,
                 "rays": np.int64, "pair_sum": np.float64}  # in merge_pilot's argument order


def _kernel_ready(idx, into, other, dtypes: dict) -> bool:
    """Whether the merge kernels apply: pixel ids (n,) of an integer dtype, and every field of
    both in the dtype zeros() makes, with matching row widths; otherwise (and where the kernels
    find an id outside [0, rows)) numpy does the same arithmetic (with its casts, negative ids
    and IndexErrors)."""
    if not (isinstance(idx, np.ndarray) and idx.ndim == 1 and idx.dtype.kind in "iu"):
        return False
    for name, dt in dtypes.items():
        a, b = getattr(into, name), getattr(other, name)
        if a.dtype != dt or b.dtype != dt or a.shape[1:] != b.shape[1:] or b.shape[0] != idx.shape[0]:
            return False
    return True
