"""Pooling of per-pixel pilot ratios num/den over image windows, sized by the pilot's hits.

A pixel's ratio (a second moment S_i, a squared mean H*, a value I) is shrunk toward a prior that
pools the same sums over a window around it (renderer.pilot, method.md (g)):

    X_pixel = (num + k * X_prior) / (den + k)

Rare events (hard case 2: a tiny bright light under pure path tracing) break a prior measured in
samples: the variance is carried by a handful of nonzero contributions ("hits"), so a 5 x 5 window
of 8-sample pilots usually holds none and predicts zero, or holds one and predicts orders of
magnitude too much. What such an estimate rests on is its number of hits, not its number of
samples. Per pixel that number is the Kish effective sample size of the pilot's camera samples,

    hits = (sum f)^2 / sum f^2      (f >= 0: exactly the number of nonzero samples if they are equal)

and every prior is topped up to `min_hits` hits: a window holding only h < min_hits borrows
(min_hits - h) hits' worth of data from the window twice as wide, which does the same in turn, up
to the whole image. A window or pixel with enough hits of its own borrows nothing, so where the
pilot sees plenty (direct light sampled at every vertex) this is the plain window prior.
"""
from __future__ import annotations

import threading
from typing import Callable

import numpy as np

from renderer.accum_kernels import kish_into
from renderer.pooling_kernels import box_sums, box_sums_image, integral_image, ratio_into, shrink_into

# lent_w, up, lent_p of a Shrinker call that borrows nothing: one 0.0 for every pixel (shrink_into)
_NOTHING = np.zeros(1)
_NO_ROWS = np.zeros(0, np.int64)  # shrink_into's ys, xs where it runs the image in order


class BoxSums:
    """Sums of per-pixel values over the k x k image window around each of n pixels (clipped at
    the edges), from a summed-area table (renderer.pooling_kernels). A whole image in order
    skips the scatter: the scheduling stage runs ~26-54 of these per job on one core while the
    farm's other workers wait (Cornell 128^2: ~27 of level_stats' ~40 ms as numpy passes).

    `table` and `at` split the two steps: one table serves every window width, and `at` sums
    only the rows asked for (the hit chain needs its wide windows at a few pixels)."""

    def __init__(self, pixels: np.ndarray, width: int, height: int):
        self.pixels, self.width, self.height = pixels, width, height
        n = width * height
        self.in_order = pixels.size == n and bool(np.all(pixels == np.arange(n)))
        self._yx: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def y(self) -> np.ndarray:
        """(n,) int64 row of each pixel (made on first use: a whole image in order needs it only
        where the hit chain sums wide windows at a few rows)."""
        return self._rows_cols()[0]

    @property
    def x(self) -> np.ndarray:
        """(n,) int64 column of each pixel (y)."""
        return self._rows_cols()[1]

    def _rows_cols(self) -> tuple[np.ndarray, np.ndarray]:
        if self._yx is None:  # (two threads may both make it: the same values)
            y, x = np.divmod(self.pixels, self.width)
            self._yx = np.ascontiguousarray(y, np.int64), np.ascontiguousarray(x, np.int64)
        return self._yx

    def table(self, values: np.ndarray) -> np.ndarray:
        """The summed-area table ((H + 1, W + 1) float64) of the n rows' values."""
        W, H = self.width, self.height
        out = np.empty((H + 1, W + 1))
        if self.in_order:
            integral_image(np.ascontiguousarray(values, np.float64), W, H, out)
        else:
            integral_image(np.bincount(self.pixels, weights=values, minlength=W * H), W, H, out)
        return out

    def at(self, table: np.ndarray, k: int, rows: np.ndarray | None = None) -> np.ndarray:
        """Window sums from `table` around every row (rows None) or the given rows (int64)."""
        if rows is None:
            out = np.empty(self.pixels.shape[0])
            if self.in_order:
                box_sums_image(table, int(k), out)
            else:
                box_sums(table, self.y, self.x, int(k), out)
            return out
        out = np.empty(rows.shape[0])
        box_sums(table, self.y[rows], self.x[rows], int(k), out)
        return out

    def __call__(self, values: np.ndarray, k: int) -> np.ndarray:
        return self.at(self.table(values), k)


def ratio(num, den):
    """num / den, 0 where den == 0 (not > 0); arrays of one shape (n,), or scalars."""
    if isinstance(num, (float, np.floating)) and isinstance(den, (float, np.floating)):
        # the scalar case (image-wide totals) without numpy's array round trip: the same IEEE
        # division, ~10x faster, and level_stats takes two per pooled ratio
        return float(num) / float(den) if den > 0 else 0.0
    num, den = np.asarray(num, np.float64), np.asarray(den, np.float64)
    if num.ndim != 1 or num.shape != den.shape:
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)
    out = np.empty(num.shape[0])
    ratio_into(np.ascontiguousarray(num), np.ascontiguousarray(den), out)
    return out


def kish_hits(samples, rows: np.ndarray | None = None) -> np.ndarray:
    """(n,) effective number of nonzero camera samples of each pixel, (sum f)^2 / sum f^2
    (0 where every sample is 0); f is the scalar estimate, >= 0 (radiance). rows: only these
    pixels' (int64 ids), in their order."""
    count, mean, m2 = ((samples.count, samples.mean, samples.m2) if rows is None
                       else (samples.count[rows], samples.mean[rows], samples.m2[rows]))
    count, mean, m2 = np.asarray(count), np.asarray(mean), np.asarray(m2)
    if count.ndim == 1 and count.dtype == np.int64 and mean.dtype == m2.dtype == np.float64:
        out = np.empty(count.shape[0])  # (one kernel pass, numpy's bytes: ~5 passes took ~30 us at 4096 cells)
        kish_into(np.ascontiguousarray(count), np.ascontiguousarray(mean), np.ascontiguousarray(m2), out)
        return out
    count = count.astype(np.float64)
    s1 = mean * count
    s2 = m2 + count * mean ** 2
    return ratio(s1 * s1, s2)


class HitPrior:
    """The chain of ever wider windows a prior borrows hits from (module docstring).

    hits (n,) per-pixel hits (kish_hits); min_hits: hits a window prior must rest on (0: off)."""

    def __init__(self, box: BoxSums, hits: np.ndarray, min_hits: float):
        self.box, self.min_hits = box, float(min_hits)
        self.hits = np.asarray(hits, np.float64)
        self.total_hits = float(self.hits.sum())
        self._window_hits: dict[int, np.ndarray] = {}
        self._lock = threading.Lock()  # shrink calls run on several threads (renderer.pilot)

    def window_hits(self, k: int) -> np.ndarray:
        with self._lock:
            if k not in self._window_hits:
                self._window_hits[k] = self.hits if k == 1 else self.box(self.hits, k)
            return self._window_hits[k]

    def missing(self, hits: np.ndarray) -> np.ndarray:
        """Hits a prior resting on `hits` still lacks, (min_hits - hits)+."""
        return np.maximum(self.min_hits - hits, 0.0)

    def _wider(self, k: int) -> list[int]:
        """Windows above k, narrowest first, up to one that spans the image from every pixel."""
        span = 2 * max(self.box.width, self.box.height) - 1
        out = []
        while k < span:
            k = 2 * k + 1
            out.append(k)
        return out

    def parent(self, tables: tuple, totals: tuple, k: int, rows: np.ndarray):
        """(prior, den_per_hit) at `rows` (int64), each (len(rows),): what their k x k windows
        borrow from, the image-wide ratio refined down through the windows wider than k, each
        topped up to min_hits hits from the next wider one; den_per_hit: units of den per hit of
        that prior. tables: the summed-area tables of num and den (BoxSums.table); totals: their
        image-wide sums.

        A window with its hits lends nothing and needs nothing wider, so each row climbs only
        until its window holds min_hits: the wide windows are summed at the few rows still short
        (the same values as summing every window of the image: each row's chain is its own)."""
        num_total, den_total = totals
        climb = []  # (width, rows, which of them are short of hits there)
        for w in self._wider(k):
            if rows.size == 0:
                break
            short = self.missing(self.window_hits(w)[rows]) > 0
            climb.append((w, rows, short))
            rows = rows[short]
        # rows short at every width borrow from the whole image
        prior = np.full(rows.shape, ratio(num_total, den_total))
        per_hit = np.full(rows.shape, den_total / max(self.total_hits, 1.0))
        for w, at, short in reversed(climb):
            h = self.window_hits(w)[at]
            num_w, den_w = self.box.at(tables[0], w, at), self.box.at(tables[1], w, at)
            lent, up = np.zeros(at.shape), np.zeros(at.shape)
            lent[short] = self.missing(h[short]) * per_hit
            up[short] = prior
            prior = ratio(num_w + lent * up, den_w + lent)
            per_hit = (den_w + lent) / np.maximum(np.maximum(h, self.min_hits), 1.0)
        return prior, per_hit


class Shrinker:
    """Shrinks per-pixel ratios num/den toward the window prior, itself shrunk toward the image;
    for moments (rare=True) the window prior is topped up to settings.prior_hits hits from wider
    windows and the pixel's own data to settings.pixel_hits hits from its window prior.

    pixels (n,) flat indices; cam (n,) camera samples; hits (n,) kish_hits; settings: a
    renderer.pilot.PilotSettings."""

    def __init__(self, pixels, width, height, cam, hits, settings):
        self.box = BoxSums(pixels, width, height)
        self.settings = settings
        self.cam_img = float(np.sum(cam))
        self.own_hits = np.asarray(hits, np.float64)
        self.chain = HitPrior(self.box, self.own_hits, settings.prior_hits)
        # id -> (the array, its operand or None until made): the operands of several calls (share)
        self._shared: dict[int, tuple[np.ndarray, tuple | None]] = {}
        # what the hit-pooled (rare) calls compute from the hits and the window alone, or from a
        # shared den too (the borrowed hits' weights depend on den, not num): made once (_once)
        self._memo: dict[tuple, object] = {}
        self._lock = threading.Lock()

    def share(self, *arrays: np.ndarray) -> None:
        """Mark arrays that several calls pass (as the same objects, unchanged meanwhile): their
        float64 values, image-wide sum and summed-area table are made once and kept while this
        Shrinker lives. level_stats passes the camera count to four calls and each level's
        intersection count to three or more: on the sparse round's 4096 cells each operand made
        again cost ~8 us of a ~40 us call."""
        for a in arrays:
            self._shared.setdefault(id(a), (a, None))

    def _operand(self, x) -> tuple[np.ndarray, np.floating, np.ndarray, bool]:
        """(values as contiguous float64, their sum, their summed-area table, whether shared) of
        a call's num or den."""
        hit = self._shared.get(id(x))
        if hit is None or hit[0] is not x:
            return self._make(x) + (False,)
        with self._lock:  # (calls run on several threads: renderer.pilot)
            hit = self._shared[id(x)]
            if hit[1] is None:
                hit = self._shared[id(x)] = (x, self._make(x))
        return hit[1] + (True,)

    def _make(self, x) -> tuple[np.ndarray, np.floating, np.ndarray]:
        a = np.asarray(x, np.float64)
        return np.ascontiguousarray(a), a.sum(), self.box.table(a)

    def _once(self, key: tuple, make: Callable[[], object]) -> object:
        """make() the first time `key` is asked for, its result after (the same bytes either way:
        each S_i and E_i call redid these, ~30 us of a rare call on the sparse round's cells)."""
        with self._lock:
            if key in self._memo:
                return self._memo[key]
        got = make()  # (outside the lock: another thread may make the same bytes meanwhile)
        with self._lock:
            return self._memo.setdefault(key, got)

    def __call__(self, num, den, strength=None, window=None, image_samples=None, rare=False):
        """(shrunk ratio, prior), both (n,): num/den pooled over a window x window neighbourhood
        (default settings.window), shrunk toward the image-wide ratio with image_samples
        camera samples' worth (default settings.image_samples), and the pixel's own ratio shrunk
        toward that with `strength` (default settings.prior_samples) camera samples' worth; with
        rare=True both also borrow the hits they lack (class docstring)."""
        (num, num_total, num_table, _), (den, den_total, den_table, den_shared) = self._operand(num), self._operand(den)
        s = self.settings
        strength = s.prior_samples if strength is None else strength
        window = s.window if window is None else window
        image_samples = s.image_samples if image_samples is None else image_samples
        totals = (num_total, den_total)
        img = ratio(*totals)
        tables = (num_table, den_table)
        # pseudo-counts: a number of camera samples' worth of this quantity's denominator
        per_sample = ratio(totals[1], self.cam_img)
        k_img, k_pix = image_samples * per_sample, strength * per_sample
        lent_w = up = lent_p = _NOTHING
        if rare and s.prior_hits > 0:
            def short():  # the window's missing hits, and the rows short of any
                missing = self.chain.missing(self.chain.window_hits(window))
                return missing, np.flatnonzero(missing > 0)
            missing, rows = self._once(("short", window), short)
            if rows.size:
                up, lent_w = np.zeros(num.shape), np.zeros(num.shape)
                up[rows], per_hit = self.chain.parent(tables, totals, window, rows)
                lent_w[rows] = missing[rows] * per_hit
        if rare and s.pixel_hits > 0:
            missing = self._once(("own",), lambda: np.maximum(s.pixel_hits - self.own_hits, 0.0))
            if self._once(("own any",), missing.any):
                def lent():  # (lent_w, like it, depends on den and the window, not on num)
                    h_w = self.chain.window_hits(window)
                    den_w = self.box.at(tables[1], window)
                    return missing * (den_w + lent_w) / np.maximum(np.maximum(h_w, s.prior_hits), 1.0)
                # (keyed by the shared den's table, which this Shrinker keeps: its id stays its own)
                lent_p = self._once(("lent_p", id(den_table), window), lent) if den_shared else lent()
        out, prior = np.empty(num.shape[0]), np.empty(num.shape[0])
        ys, xs = (_NO_ROWS, _NO_ROWS) if self.box.in_order else (self.box.y, self.box.x)  # (unread in order)
        shrink_into(num, den, tables[0], tables[1], ys, xs, self.box.in_order, int(window), float(img), float(k_img),
                    lent_w, up, float(k_pix), lent_p, out, prior)
        return out, prior
