"""Per-pixel rates r_1..r_L: split (r > 1), Russian roulette (r < 1) or neither (r = 1).

Two problems, both solved per pixel by exact coordinate descent (`renderer.rates_kernel`, method.md
(f) "Coordinate descent (recommended)") on the exact variance of `renderer.variance`, which includes
the stochastic-rounding term kappa of the 1/r-weighted scheme the tracer uses:

  `optimal_rates`   minimise Var[F] * C (efficiency; N then follows from the tolerance);
  `cheapest_rates`  minimise C subject to Var[F] <= target (hard case 4: when the tolerance needs
                    fewer than N_min camera samples, N is fixed and the rates are lowered instead);
  `tightened_rates` its cheap form for a small slack (N rounded up by ceil): lower one rate at a
                    time to the target.

Rates are clamped to [r_min, r_max] and the expected rays per camera sample C to `max_rays`
(breadth cap); the clamps are exact constraints of the optimisation, not an afterthought.
Inputs are the arrays of a `renderer.pilot.LevelStats` (V0 (n,), Vs/Hs/p (n, L), t (n, L+1)).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from renderer import rates_kernel
from renderer.reduce_kernels import column_sums
from renderer.strata_rates_kernel import outer_into, strata_first_rates
from renderer.workpool import default_threads, pool, threads_for
from renderer.variance import survival


@dataclass(frozen=True)
class RateSettings:
    """Bounds and solver tolerances of the rate optimiser.

    r_min, r_max: clamp of every rate (rays spawned per intersection). EARS's [0.05, 20]: 1/r_min
      bounds the roulette weight (fireflies, hard case 8) and r_max the split fan-out.
    max_rays: breadth cap, expected rays per camera sample (C in rays) the rates may cost.
    max_sweeps, rtol: coordinate-descent stop (sweeps over all levels; max relative rate change).
    """

    r_min: float = 0.05  # rays per intersection
    r_max: float = 20.0  # rays per intersection
    max_rays: float = 64.0  # expected rays per camera sample
    max_sweeps: int = 200
    rtol: float = 1e-12
    # threads the per-pixel searches run on (None: the process's cores). Pixels are independent,
    # so the rates do not depend on it; the scheduling stage runs alone between the pilot and
    # the final stage, with the other cores idle
    threads: int | None = None

    def __post_init__(self):
        if not (0.0 < self.r_min <= 1.0 <= self.r_max) or not np.isfinite(self.r_max):
            raise ValueError(f"need 0 < r_min <= 1 <= r_max < inf, got [{self.r_min}, {self.r_max}]")
        if not self.max_rays > 0.0:
            raise ValueError(f"max_rays must be positive, got {self.max_rays}")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads must be >= 1 or None, got {self.threads}")


# pixels per block of the threaded searches, at least: blocks are handed out as threads come free,
# since the costly pixels cluster (a Lagrange search on the Cornell box's edges, none on a flat
# wall). Each block costs a pool submission (~35 us), as much as 512 pixels of the one-level closed
# forms take, so a big image gets bigger blocks: BLOCKS_PER_THREAD of them per thread
BLOCK_PIXELS = 512
BLOCKS_PER_THREAD = 4
# Below renderer.workpool.MIN_PARALLEL_PIXELS the scheduling stage runs on one thread, but a
# search over at least this many pixels is still cut into one contiguous piece per thread, the
# caller taking the last: one nogil call per thread, so no thread waits on another's GIL as the
# many small pieces did. Measured, optimal_rates inside whole low mountain jobs at relMSE 1e-3:
# 256^2 (16384 blocks) 6.2 -> 3.7 ms. At 128^2 (4096 blocks), once the one-level searches took
# ~0.15 ms (rates_kernel.optimise_efficiency), waking the idle second thread cost more than its
# half saved: the scheduling stage 4.50 -> 4.31 ms unsplit (medians of 41 jobs, twice)
SPLIT_PIXELS = 8192


def _per_pixel(kernel, rows: tuple, scalars: tuple, out_rows: tuple, threads: int | None) -> None:
    """kernel(*rows, *scalars, *out_rows) over blocks of pixels on `threads` threads (the rows:
    (n, ...) arrays, out_rows written in place); the kernels release the GIL, and each pixel's
    result is the same whichever block or thread computes it."""
    n = rows[0].shape[0]
    k = threads_for(n, threads)
    if k <= 1 and n >= SPLIT_PIXELS:
        _in_pieces(kernel, rows, scalars, out_rows, min(threads or default_threads(), n // BLOCK_PIXELS))
        return
    if k <= 1 or n <= BLOCK_PIXELS:
        kernel(*rows, *scalars, *out_rows)
        return

    size = max(BLOCK_PIXELS, -(-n // (BLOCKS_PER_THREAD * k)))

    def block(a: int) -> None:
        b = min(a + size, n)
        kernel(*(x[a:b] for x in rows), *scalars, *(x[a:b] for x in out_rows))

    list(pool(k).map(block, range(0, n, size)))


def _in_pieces(kernel, rows: tuple, scalars: tuple, out_rows: tuple, k: int) -> None:
    """The kernel over k contiguous pieces of the n rows, k - 1 on the pool and the last on the
    calling thread (SPLIT_PIXELS: why)."""
    n = rows[0].shape[0]
    if k <= 1:
        kernel(*rows, *scalars, *out_rows)
        return
    cuts = [n * i // k for i in range(k + 1)]
    piece = lambda a, b: kernel(*(x[a:b] for x in rows), *scalars, *(x[a:b] for x in out_rows))  # noqa: E731
    futures = [pool(k).submit(piece, a, b) for a, b in zip(cuts[:-2], cuts[1:-1])]
    piece(cuts[-2], cuts[-1])
    for f in futures:
        f.result()


def _arrays(stats):
    """Contiguous float64 inputs of the kernels from a LevelStats."""
    f = lambda x: np.ascontiguousarray(x, dtype=np.float64)  # noqa: E731
    return f(stats.V0), f(stats.Vs), f(stats.Hs), f(survival(stats.p)), f(stats.t)


def optimal_rates(stats, settings: RateSettings = RateSettings()) -> np.ndarray:
    """Rates minimising Var[F] * C per pixel, shape (n, L), within the settings' clamps.

    Pixels with nothing measurable at some level keep rate 1 there (no evidence to split or
    roulette); every returned rate is finite and in [r_min, r_max]."""
    V0, Vs, Hs, P, t = _arrays(stats)
    out = np.ones_like(Vs)
    _per_pixel(rates_kernel.optimise_efficiency, (V0, Vs, Hs, P, t),
               (settings.r_min, settings.r_max, settings.max_rays, settings.max_sweeps, settings.rtol),
               (out,), settings.threads)
    B = getattr(stats, "B", None)
    if B is not None and out.shape[1]:
        _per_pixel(strata_first_rates, (V0, Vs, Hs, P, t, strata_choice(B, Vs[:, 0])),
                   (settings.r_max, settings.max_rays), (out,), settings.threads)
    return out


def strata_choice(B: np.ndarray, V1: np.ndarray) -> np.ndarray:
    """(n, K_MODEL - 1) the between-cell variances B(k) the strata step raises r_1 on
    (renderer.strata_rates_kernel): each pixel's V_1 (n,) times the image's share of V_1 that
    B(k) (n, K_MODEL - 1, the pilot's per-pixel estimates) is, clipped to [0, 1].

    Why not the pixel's own estimate: it is unbiased but noisy (a few sibling pairs per pixel),
    and rates chosen on it go up where its noise is high, which is where it then predicts too
    little variance. Measured (tests/renderer/test_prediction.py's low mountain, 32^2, 8 seeds,
    share of the sized pixels predicted within [0.4, 2.5] of the measured variance): no strata
    step 0.70, the step on the pixels' own B 0.67, on this share 0.69; in jobs both steps took the
    same rays (Cornell 128^2 at 1e-3: 20.9 -> 20.0 M, radiosity box 27.1 -> 25.7 M, at the same
    achieved error). The plan's prediction keeps the pixel's own B (renderer.variance)."""
    V1 = np.asarray(V1, np.float64)
    B = np.asarray(B, np.float64)
    share = column_sums(B) / max(float(V1.sum()), np.finfo(float).tiny)
    if B.ndim != 2:
        return np.ascontiguousarray(V1[:, None] * np.clip(share, 0.0, 1.0)[None, :])
    # (kernels: numpy's sums and products; its passes took ~0.1 ms of the sparse round's schedule)
    out = np.empty((V1.shape[0], share.shape[0]))
    outer_into(np.ascontiguousarray(V1), np.clip(share, 0.0, 1.0), out)
    return out


def cheapest_rates(stats, var_target: np.ndarray, start: np.ndarray,
                   settings: RateSettings = RateSettings()) -> np.ndarray:
    """Rates of least cost C with Var[F] <= var_target (n,), starting from feasible rates `start`.

    Pixels where `start` already misses the target, or whose variance is 0, keep `start`; the
    result is never costlier than `start`. Returns a new (n, L) array."""
    V0, Vs, Hs, P, t = _arrays(stats)
    out = np.array(start, dtype=np.float64, order="C", copy=True)
    target = np.ascontiguousarray(var_target, dtype=np.float64)
    _per_pixel(rates_kernel.optimise_min_cost, (V0, Vs, Hs, P, t, target),
               (settings.r_min, settings.r_max, settings.max_rays, settings.max_sweeps, settings.rtol),
               (out,), settings.threads)
    return out


def tightened_rates(stats, var_target: np.ndarray, start: np.ndarray,
                    settings: RateSettings = RateSettings()) -> np.ndarray:
    """`start` with one rate at a time lowered, the most cost-saving first, until Var[F] meets
    var_target (n,): the cheap form of `cheapest_rates` for a small slack (N rounded up).
    Pixels with var_target <= 0, or that `start` does not meet, keep `start`. New (n, L) array."""
    V0, Vs, Hs, P, t = _arrays(stats)
    out = np.array(start, dtype=np.float64, order="C", copy=True)
    target = np.ascontiguousarray(var_target, dtype=np.float64)
    _per_pixel(rates_kernel.tighten_all, (V0, Vs, Hs, P, t, target), (settings.r_min,), (out,),
               settings.threads)
    return out


def clamp_counts(rates: np.ndarray, settings: RateSettings, cost: np.ndarray) -> dict[str, int]:
    """How many (pixel, level) rates sit on a clamp, and how many pixels on the breadth cap."""
    eps = 1e-9
    return {
        "rate_at_min": int(np.sum(rates <= settings.r_min * (1 + eps))),
        "rate_at_max": int(np.sum(rates >= settings.r_max * (1 - eps))),
        "breadth_capped": int(np.sum(cost >= settings.max_rays * (1 - 1e-6))),
    }
