"""Per-level statistics of each pixel from the pilot: V_0, V_i*, H*_{i-1}, p_i, t_i (method.md (g)).

The pilot spawns m_i >= 2 rays at every i-th intersection and fills `SampleSums` (the camera
samples' Welford mean / M2) and `PilotSums` (per-level sums over intersections, accum.py). Raw
per-pixel ratios of those sums are

    S_0 = M2 / (count - 1)          S_i = s2_sum_i / n_int_i        E_i = h_sum_i / n_int_i  (H*_{i-1})
    p_i = n_int_i / n_par_i          t_0 = rays_0 / count             t_i = rays_i / (n_int_i m_i)

and the pilot's own splitting is removed by V_L* = S_L, V_i* = S_i - p_{i+1} S_{i+1} / m_{i+1},
V_0 = S_0 - p_1 S_1 / m_1. Everything below level L (the tracer's rate-1 tail) is lumped into L.

Robustness layer (hard-cases.md 1, 2, 3, 5, 7). Small pilots make these differences noisy and
often negative, so every raw ratio num/den is shrunk toward a prior before the corrections:

    X_pixel = (num + k * X_prior) / (den + k),    k = prior_samples camera samples' worth of den

X_prior pools the same sums over a `window` x `window` neighbourhood in the image, itself shrunk
toward the image-wide ratio. This is the paper's "bias the original guess toward the optimum rate,
where the amount of bias should be based on the size of the pilot set": the weight of the pixel's
own data is den / (den + k), which grows with the pilot size. Then V's are floored at
`relative_floor` times the uncorrected S (the corrections overshoot where the truth is small) and
H at 0, and pixels whose pilot camera samples are all zero get the rule-of-three floor
V_0 >= (3 / P) E_prior[F^2] (P samples that all missed bound the hit probability by about 3/P at
95%). Defaults are chosen in tests/renderer/test_pilot.py by measured effect (see PilotSettings).

Rare events (hard case 2: a tiny bright light under pure path tracing) carry the moments in a
handful of nonzero samples, so the moments S_0, S_i, E_i rest on hits, not samples: their priors
borrow from ever wider windows until they hold `prior_hits` hits, and a pixel with fewer than
`pixel_hits` of its own borrows the rest from its prior (renderer.pooling). V_0 is taken from the
pixel's own S_0 and S_1 (one hit enters both and cancels), only its floor from the pooled S_0.
Where every pixel and window has its hits nothing is borrowed and the numbers are unchanged.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from renderer.accum import PilotSums, SampleSums
from renderer.accum_kernels import upper_bound_into
from renderer.dof_kernels import effective_dof_into
from renderer.reduce_kernels import all_finite, column_sums
from renderer.pooling import Shrinker, kish_hits
from renderer.pooling_kernels import class_window_sums, dense_ids
from renderer.strata import K_MODEL
from renderer.variance import running_product
from renderer.workpool import run_all, threads_for


@dataclass(frozen=True)
class LevelStats:
    """Per-pixel inputs of the rate optimiser and the variance model; n pixels, L levels.

    V0 (n,)     V_0: variance over the pixel area of the camera sample's expected value
    Vs (n, L)   V_i* (column i-1): variance level i adds, per i-th intersection that exists
    Hs (n, L)   H*_{i-1}: mean squared expected value of a level-i ray, per i-th intersection
    p  (n, L)   p_i: probability that a level-(i-1) ray spawns level i
    t  (n, L+1) t_0 rays per camera ray (1), t_i rays per level-i ray (continuation + shadow
                rays; t_L: all tail rays per level-L ray)
    I  (n,)     pilot estimate of the pixel value (scalar mean(RGB), linear radiance)
    n_pilot (n,) int64 pilot camera samples;  all_zero (n,) bool: every pilot sample was 0
    dof (n,) effective degrees of freedom of the pixel's variance estimate (inf: exact), for
      the budget's correction of E[Var / Var_hat] > 1 (renderer.budget.jensen_factor)
    intersections (n, L) int64: the pilot's i-th intersections (how much data level i had)
    Variances in squared pixel units (linear radiance of the scalar), all float64, all finite.
    """

    V0: np.ndarray
    Vs: np.ndarray
    Hs: np.ndarray
    p: np.ndarray
    t: np.ndarray
    I: np.ndarray
    n_pilot: np.ndarray
    all_zero: np.ndarray
    intersections: np.ndarray
    dof: np.ndarray | None = None
    # (n,) the value relative targets use: min(I, its 3 x 3 pooled mean, own_upper_bound)
    I_low: np.ndarray | None = None
    # (n,) nonzero pilot camera samples (Kish count, renderer.pooling.kish_hits): what the
    # moments rest on; a pilot whose whole image saw only a few is too small for any pooling
    hits: np.ndarray | None = None
    # (n, K_MODEL - 1) B_1(k), k = 2..K_MODEL (column k - 2): the between-cell variance of a
    # level-1 ray's expected value over k strata (renderer.strata), per first intersection like
    # Vs[:, 0]; what a split into k stratified children removes (renderer.variance.
    # strata_reduction). None: the children are independent
    B: np.ndarray | None = None

    @property
    def levels(self) -> int:
        return self.Vs.shape[1]

    def lumped(self, L: int) -> "LevelStats":
        """The same pixels modelled with L levels: levels > L run at rate 1 and fold into L.

        V_L* += sum_{i>L} (P_i / P_L) V_i*, t_L += sum_{i>L} (P_i / P_L) t_i; H*_{L-1} is
        unchanged (what a level-L ray is expected to return does not depend on deeper rates)."""
        if not 1 <= L <= self.levels:
            raise ValueError(f"L must be in [1, {self.levels}], got {L}")
        if L == self.levels:
            return self
        # P_i / P_L for i > L: products of p_{L+1}..p_i
        ratio = running_product(self.p[:, L:])
        Vs, t = _leading(self.Vs, L), _leading(self.t, L + 1)
        Vs[:, L - 1] += (ratio * self.Vs[:, L:]).sum(axis=1)
        t[:, L] += (ratio * self.t[:, L + 1:]).sum(axis=1)
        return replace(self, Vs=Vs, Hs=_leading(self.Hs, L), p=_leading(self.p, L), t=t,
                       intersections=_leading(self.intersections, L))


def _leading(a: np.ndarray, k: int) -> np.ndarray:
    """a[:, :k] of an (n, m) array as a new C-contiguous one, column by column: the same values,
    where numpy's copy of the strided slice ran its inner loop along each row of k >= 2 (~18 us
    for 4096 x 2; column by column ~4)."""
    out = np.empty((a.shape[0], k), a.dtype)
    for j in range(k):
        out[:, j] = a[:, j]
    return out


@dataclass(frozen=True)
class PilotSettings:
    """Pooling and shrinkage of the pilot estimates.

    window: side of the square neighbourhood pooled as the prior (pixels; odd; 1 = the pixel
      itself, so only the image-wide prior is left). camera_window: the same for S_0, whose
      prior pools only the nearest neighbours and not the image (V_0 jumps by orders of
      magnitude across edges; measured on the Cornell box at 24^2 with an 8-sample pilot,
      predicted / measured Var[F] per pixel, median: 5 x 5 window + image prior 1.79, 3 x 3
      window without it 1.03; tests/renderer/test_prediction.py). prior_samples: strength k of the shrinkage of
      the per-level ratios (S_i, H*, p_i, t_i) toward the prior, in pilot camera samples' worth of
      data. camera_prior_samples: the same for S_0 (weaker: V_0 changes abruptly across edges,
      the deeper levels smoothly). image_samples: strength of the window prior's shrinkage toward
      the image-wide ratio (camera samples). relative_floor: V_i* >= relative_floor * S_i.
      prior_hits: nonzero camera samples (Kish count) a window prior of the moments must rest
      on before it stops borrowing from wider windows; pixel_hits: the same for the pixel's own
      data against its prior (0 and 0: sample-based pooling only). Measured on hard case 2
      (tests/renderer/test_hard_scenes.py's settings, 128-sample pilot, 8 seeds): the median
      predicted / measured Var[F] per seed 1.1-2.2 (sample-based: 0.13-0.29), its q75/q25 over
      pixels 4.4-6.1 (26-86), the achieved (error / target)^2 1.05-1.8 (2.95-3.7); prior_hits
      16 or pixel_hits 4 (4 seeds) changed neither by more than the seeds do. On the Cornell box
      and gap_room (calibration bench scenes at 32^2, same pilots and reference) the achieved
      errors move by < 1.5% and < 6%; level_stats at 128^2 takes ~34 ms instead of ~22.

    Defaults, measured on a 24 x 24 synthetic image of five ray trees in 8 x 8 blocks
    (m = (4, 4, 3), pixel_absolute 0.05, 4 seeds; "loss" = true Var*C at the chosen rates over the
    true optimum, "Var/tau" = true variance achieved over the target, mean over pixels):
                                       8-sample pilot               32-sample pilot
                                   loss  Var/tau  >2 tau         loss  Var/tau  >2 tau
      no pooling, floor 0.01       1.37   5.38    29.8%          1.12   1.23     8.9%
      k=8, k0=8, floor 0.01        1.85   1.00     7.6%          1.45   0.98     4.9%
      k=4, k0=2, floor 0.1 (dflt)  1.61   1.06    10.2%          1.26   0.95     2.6%
      k=16, k0=2, floor 0.1        1.73   0.97     7.0%          1.39   0.90     2.0%
    Shrinkage trades rate efficiency (the blocks' boundaries mix unlike pixels) for calibration:
    without it the under-estimated pixels (rare bright paths missed by the pilot, Jensen) miss the
    tolerance by 5x on average; the tolerance is the promise, so calibration wins. window 3 or 7
    and image_samples 64 measured worse on both counts. Re-checked by
    tests/renderer/test_pilot.py::test_default_shrinkage_calibrates_small_pilots.
    """

    window: int = 5
    camera_window: int = 3
    prior_samples: float = 4.0
    camera_prior_samples: float = 2.0
    image_samples: float = 16.0
    relative_floor: float = 0.1
    prior_hits: float = 8.0
    pixel_hits: float = 2.0
    # Where level_stats is given the cells' classes (the sparse round's blocks,
    # renderer.sparse_pilot.corner_classes), V_0 is made of S_0 and S_1 pooled over the cells of
    # the cell's own class in a class_window x class_window window (class_edge_window for the
    # classes of edge cells), nothing else: two samples a block cannot tell V_0 from its noise,
    # and a class holds no edge to blur. Measured (image_relmse, 128^2, final rays x achieved
    # relMSE over the target, achieved from the spread of 16-48 seeds against a 512-spp
    # reference; the plan-quality study): low mountain 1e-3 298k -> 240k (a 64-sample pilot's
    # V_0 swapped in: 224k), high mountain 1e-3 494k -> 425k (396k), Cornell 4e-3 5.34 -> 5.24 M
    # (within its noise; at 1e-3 its pilot is completed to a plain one and nothing changes);
    # windows of 9 / 9 blocks 247k / 427k, 33 / 17 233k / 409k; the edge cells of all
    # kinds pooled as one class cost the Cornell box at 4e-3 4-14% (the light's outline lent the
    # walls' corners its V_0).
    # class_dof: the Jensen factor's dof (LevelStats.dof) of a cell of a surface class, at least
    # (edge classes keep the camera level's: their cells' V_0 differ among themselves): its V_0
    # is nearly exact, the rest of Var[F] is S_1's, shrunk toward its window with ~10 dof on the
    # mountains' blocks, and the sum has more. With the plain 9 the low mountain at 4e-3
    # delivered 0.83 of its target, with 12 0.87 (without the classes 0.86), with S_1's
    # ~10 0.85; the sum's dof by Satterthwaite (V_0 exact) gave 0.90-0.91, but where V_0
    # dominates (the high mountain's creases) it under-sized the plan, the one-round check
    # topped it up (an extra round), and the high mountain took 3-4% more rays x error; 12 on
    # the edge cells too: the high mountain at 4e-3 measured 1.12x its prediction, was topped up
    # in most seeds, and its time x error was 6% above that with the edges at 9 (32 seeds)
    class_window: int = 17
    class_edge_window: int = 17
    class_dof: float = 12.0
    # class_outlier: a cell whose own S_0 is over this many times its class window's without it
    # is pooled in no class (it keeps the plain V_0, and lends the class nothing). The low
    # mountain's ground has a convex corner inside one block whose four corners see the sky: its
    # S_0 0.22, 2e5 x the sky class's, lent ~2e-3 to the sky blocks around it, and the plan gave
    # ~200 of those zero-variance pixels 5-12 samples (best: 1; the sky's mean N 1.21 -> 1.04 at
    # 128^2, 1e-3). Two samples a cell put its own S_0 above 1000 x its class's only in ~1e-12
    # of cells of a homogeneous class. At 128^2 and 1e-3 (24 seeds, final rays x achieved
    # relMSE over the target, from the spread) it flags one block on each mountain: low 218k ->
    # 217k (at 30 218k), high 416k -> 416k (at 30 its 3 flagged blocks took 424k: a sky block's
    # plain V_0, with the Jensen dof of its own few samples)
    class_outlier: float = 1000.0
    threads: int | None = None  # threads the pooled ratios run on (None: the process's cores)

    def __post_init__(self):
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads must be >= 1 or None, got {self.threads}")
        if min(self.window, self.camera_window) < 1 or (self.window * self.camera_window) % 2 == 0:
            raise ValueError(f"window must be a positive odd number of pixels, got {self.window}")
        if min(self.class_window, self.class_edge_window) < 1 or (self.class_window * self.class_edge_window) % 2 == 0:
            raise ValueError("class windows must be positive odd numbers of cells")
        if not self.class_dof > 0:
            raise ValueError(f"class_dof must be > 0, got {self.class_dof}")
        if min(self.prior_samples, self.camera_prior_samples, self.image_samples,
               self.relative_floor, self.prior_hits, self.pixel_hits) < 0:
            raise ValueError("prior strengths and relative_floor must be >= 0")


def _effective_dof(own: np.ndarray, k: float) -> np.ndarray:
    """Degrees of freedom of a sample variance with `own` (n,) dof shrunk toward a (nearly
    exact) prior with k dof: the weight w = own / (own + k) scales its variance by w^2, so
    nu = own / w^2 = (own + k)^2 / own (inf where the pixel has no samples of its own)."""
    own = np.asarray(own, np.float64)
    if own.ndim == 1:  # (one kernel pass, the same bytes)
        out = np.empty(own.shape[0])
        effective_dof_into(np.ascontiguousarray(own), float(k), out)
        return out
    own = np.maximum(own, 0.0)
    with np.errstate(divide="ignore"):
        return np.where(own > 0, (own + k) ** 2 / np.where(own > 0, own, 1.0), np.inf)


CONSISTENT_Z = 3.0  # standard errors above the pixel's own pilot mean that a pooled I may reach


def own_upper_bound(samples: SampleSums) -> np.ndarray:
    """(n,) mean + CONSISTENT_Z SE of the pixel's own pilot samples (inf where they do not bound
    its value: fewer than 2 samples, or all zero, whose SE is 0 and whose pooled I is their only
    information). A relative target must not rest on a value the pixel's own data contradict.

    The pooled I of a pixel beside an emitter borrows the light (Cornell 48^2: own pilot mean
    0.057, pooled I 1.8, truth 0.074), and a target relative to that bought ~1 sample where the
    truth needs hundreds: with pixel_relative 0.05 the top 2% of pixels carried half the squared
    error, and the mean (error / target)^2 was 1.34 (0.1: 1.12). Bounded at 3 SE it is 0.84
    (0.79) for 20-26% more rays; at 2 SE the same for 27%; a bound from below on pixels whose
    mean one sample dominates (mean - SE) changed nothing there and doubled gap_room's rays.
    """
    n = samples.count
    if n.ndim == 1 and n.dtype == np.int64 and samples.mean.dtype == samples.m2.dtype == np.float64:
        out = np.empty(n.shape[0])  # (one kernel pass, numpy's bytes: its ~8 passes took ~40 us at 4096 cells)
        upper_bound_into(np.ascontiguousarray(n), np.ascontiguousarray(samples.mean),
                         np.ascontiguousarray(samples.m2), CONSISTENT_Z, out)
        return out
    se = np.sqrt(samples.variance() / np.maximum(n, 1))
    return np.where((n >= 2) & (samples.mean > 0), samples.mean + CONSISTENT_Z * se, np.inf)


# The class of the cells whose V_0 stays the plain one (pooled over their 3 x 3 neighbours, whatever
# their classes) where level_stats is given classes: the blocks the sun's disc may fall in
# (renderer.sparse_pilot.sun_classes) and those an emitter's outline crosses (outline_classes),
# where a light or the sun smaller than a block may miss its corners and its 2 samples
PLAIN_CLASS = int(np.iinfo(np.int64).min)


def class_pooled_v0(samples: SampleSums, pilot: PilotSums, p1: np.ndarray, m1: np.ndarray,
                    classes: np.ndarray, width: int, height: int, settings: PilotSettings) -> np.ndarray:
    """(n,) V_0 of a grid's cells (all width x height of them, in order) from S_0 and S_1 pooled
    over the cells of their own class (PilotSettings.class_window; class_edge_window for the
    negative, edge classes): max(S_0 - p_1 S_1 / m_1, relative_floor S_0); NaN where the window
    holds no camera sample variance, and on the cells of PLAIN_CLASS (the caller keeps its own
    V_0 there)."""
    classes = np.asarray(classes, np.int64)
    half = np.where(classes < 0, settings.class_edge_window // 2, settings.class_window // 2).astype(np.int64)
    dense = np.empty(classes.shape[0], np.int64)
    n_ids = dense_ids(classes, 4 * classes.shape[0], dense)  # (the classes' ids are small: corner_classes)
    if n_ids < 0:
        ids, dense = np.unique(classes, return_inverse=True)
        n_ids = ids.size
    count = samples.count.astype(np.float64)
    values = np.empty((classes.shape[0], 4))  # (filled column by column: np.stack took ~3x as long)
    values[:, 0], values[:, 1] = samples.m2, np.maximum(count - 1.0, 0.0)
    values[:, 2], values[:, 3] = pilot.s2_sum[:, 1], pilot.n_int[:, 1]
    out = np.empty_like(values)
    dense = np.ascontiguousarray(dense.reshape(-1), np.int64)
    class_window_sums(values, dense, int(n_ids), half, int(width), int(height), out)
    outlier = _class_outliers(values, out, settings.class_outlier)
    if outlier.any():  # pooled again without them, who keep their plain V_0
        values[outlier] = 0.0
        class_window_sums(values, dense, int(n_ids), half, int(width), int(height), out)
    with np.errstate(divide="ignore", invalid="ignore"):
        S0 = np.where(out[:, 1] > 0, out[:, 0] / out[:, 1], np.nan)
        S1 = np.where(out[:, 3] > 0, out[:, 2] / out[:, 3], 0.0)
    V0 = np.maximum(S0 - p1 * S1 / m1, np.maximum(settings.relative_floor * S0, 0.0))
    return np.where((classes == PLAIN_CLASS) | outlier, np.nan, V0)


def _class_outliers(values: np.ndarray, sums: np.ndarray, ratio: float) -> np.ndarray:
    """(n,) bool: the cells whose own camera-sample variance S_0 (values' columns 0, 1: M2 and
    its dof) is over `ratio` times their class window's without them (sums: the window sums of
    values, the cell's own included). Such a cell holds what its class's geometry does not: a
    shape's convex corner poking into a block whose four corners all see the sky (the low
    mountain's ground, S_0 0.22 in a sky class of ~1e-6, lent 2e-3 to the 17 x 17 blocks around
    it). On the mountains at 128^2 the surface blocks read under 30x their class and one edge
    block 100-1000x, below PilotSettings.class_outlier."""
    m2, dof = values[:, 0], values[:, 1]
    rest_m2, rest_dof = sums[:, 0] - m2, sums[:, 1] - dof
    # own S_0 > ratio * the rest's, multiplied out (no division by a zero dof)
    return (dof > 0) & (rest_dof > 0) & (m2 * rest_dof > ratio * rest_m2 * dof)


def level_stats(samples: SampleSums, pilot: PilotSums, m, width: int, height: int,
                pixels: np.ndarray, settings: PilotSettings = PilotSettings(),
                classes: np.ndarray | Callable[[], np.ndarray] | None = None,
                outline: tuple[np.ndarray, np.ndarray] | None = None) -> LevelStats:
    """Corrected, pooled, shrunk, floored per-level estimates of the n pilot pixels.

    samples: the pilot's camera-sample accumulators (n pixels); pilot: its PilotSums (n, L+1);
    m: pilot rates m_1..m_L (integers >= 2, shape (L,) or (n, L)); width, height: image size;
    pixels (n,): flat index y * width + x of each row. Pixels with no pilot samples get the
    prior's values; nothing returned is NaN or Inf. classes (n,) int64: where given (every
    pixel of the grid, in order: the sparse round's blocks, renderer.sparse_pilot.corner_classes),
    V_0 is pooled within each pixel's class (class_pooled_v0); or a function returning them (or
    None: no classes), called once the pooled ratios are done, so that another thread may
    compute them meanwhile (renderer.local: renderer.workpool.in_background). outline: (quiet,
    seen), (n,) bool each, from the emitter outlines' own camera rays (renderer.emitter_edges.
    outline_cells): a quiet cell's camera-level quantities (V_0's S_0, I, the all-zero rule's
    second moment) are pooled over its windows without the seen cells (why: at `quiet` below)."""
    L = pilot.levels
    pixels = np.asarray(pixels, dtype=np.int64)
    n = pixels.size
    if samples.count.shape != (n,) or pilot.s2_sum.shape != (n, L + 1):
        raise ValueError("samples, pilot and pixels must describe the same n pixels")
    # the whole grid in order (every schedule's) is distinct and in range: its checks skipped
    whole = n == width * height and np.array_equal(pixels, np.arange(n))
    if n and not whole and (pixels.min() < 0 or pixels.max() >= width * height
                            or np.bincount(pixels, minlength=width * height).max() > 1):
        raise ValueError("pixels must be distinct flat indices in [0, width * height)")
    m = np.asarray(m, dtype=np.float64)
    # (checked before the broadcast: its (n, L) comparison took ~30 us for the same answer)
    if n and np.any(m < 2):
        raise ValueError("pilot rates m_i must be >= 2 (a level with m_i = 1 has no "
                         "per-intersection variance: lump it into the level above)")
    m = np.broadcast_to(m, (n, L))
    count = samples.count.astype(np.float64)
    hits = kish_hits(samples)
    shrink = Shrinker(pixels, width, height, count, hits, settings)
    dof_cam = np.maximum(count - 1.0, 0.0)  # what S_0's M2 is over

    # the pooled ratios are independent: they run on every core (renderer.workpool), each
    # the same bytes on whichever thread; named pieces, gathered below
    cw = settings.camera_window
    by_class = classes is not None and L > 0
    if by_class and not whole:
        raise ValueError("classes need every pixel of the grid, in order")

    def camera_level(keep: np.ndarray | None):
        """The camera level's pooled pieces, every window holding the cells `keep` (n,) bool alone
        (None: all of them): V_0's S_0, and I, I_near and local_second."""
        w = (lambda a: a) if keep is None else (lambda a: np.where(keep, a, 0.0))  # noqa: E731
        # (one object each where several calls pass it: Shrinker.share)
        cam, value, m2, spread = w(count), w(samples.mean * count), w(samples.m2), w(dof_cam)
        shrink.share(cam, value, m2, spread)
        # V_0 jumps by orders of magnitude across edges: its prior pools only the 3 x 3 neighbours
        # (a pixel beside a bright edge may straddle it, so it borrows the edge's variance) and
        # not the image, whose mean the few brightest edges dominate (it would lift every V_0)
        s0 = lambda: shrink(m2, spread, settings.camera_prior_samples,  # noqa: E731
                            window=cw, image_samples=0.0)[0]
        return s0, {
            "I": lambda: shrink(value, cam)[0],
            # the pixel_relative target scales with I, and a pilot that caught one rare bright sample
            # (a light's rim) over-states it: take the lower of the pixel's and its neighbourhood's
            "I_near": lambda: shrink(value, cam, window=cw, image_samples=0.0)[1],
            # what a nonzero sample would weigh comes from the 3 x 3 neighbours only: the wider, image-
            # shrunk prior let a dark border strip borrow the lit walls' second moment, and its
            # 1/(I^2 + eps) relMSE weight then bought it ~40x the samples it needs (Cornell 64^2,
            # 6-sample pilot: 0.85-0.95x uniform's rays at equal relMSE -> 0.98-1.09x; /tmp study in
            # the session-3 note)
            "local_second": lambda: shrink(w(samples.m2 + count * samples.mean ** 2), cam, window=cw,
                                           image_samples=0.0)[1],
        }

    s0, camera = camera_level(None)
    v0_pieces = {
        "S0": s0,
        "S0_rare": lambda: shrink(samples.m2, dof_cam, settings.camera_prior_samples,
                                  window=cw, image_samples=0.0, rare=True)[0],
        # V_0's own S_1 (below): locally pooled, without borrowed hits
        "S1_own": lambda: shrink(pilot.s2_sum[:, 1], pilot.n_int[:, 1].astype(np.float64))[0],
    }
    pieces = {
        # (pooled by class, V_0 needs these only where a class window holds no variance: below)
        **({} if by_class else v0_pieces),
        **camera,
        "t0": lambda: shrink(pilot.rays[:, 0], count)[0],  # (count: camera_level(None)'s shared cam)
    }
    # A pixel beside an emitter's outline borrows the outline pixels' V_0 (the light's c (1 - c)
    # E^2) through its 3 x 3 prior, and their brightness through I's: the pooling's guard against
    # a pilot that missed a light the pixel straddles. Where the outline's own camera rays
    # (renderer.emitter_edges, 512 a pixel) saw no emission in the pixel ("quiet"), that guard has
    # nothing to guard, and the borrowed variance over-sized it: measured / predicted variance
    # 1/5 (Cornell) to 1/1000 (radiosity box) there, and in the pixel modes those pixels took
    # 10-70% of the samples (bench/untuned_calibration.py). So a quiet pixel pools its
    # camera-level quantities without the pixels whose outline rays saw emission ("seen").
    quiet = None if outline is None or not np.any(outline[0]) else np.asarray(outline[0], np.bool_)
    if quiet is not None:
        s0_quiet, camera_quiet = camera_level(~np.asarray(outline[1], np.bool_))
        v0_pieces["S0_quiet"] = s0_quiet
        pieces.update({k + "_quiet": f for k, f in camera_quiet.items()})
        if not by_class:
            pieces["S0_quiet"] = s0_quiet
    n_ints = [pilot.n_int[:, i].astype(np.float64) for i in range(1, L + 1)]
    shrink.share(*n_ints)
    for i in range(1, L + 1):
        n_int = n_ints[i - 1]
        pieces[("S", i)] = lambda i=i, n_int=n_int: shrink(pilot.s2_sum[:, i], n_int, rare=True)[0]
        pieces[("E", i)] = lambda i=i, n_int=n_int: shrink(pilot.h_sum[:, i], n_int, rare=True)[0]
        pieces[("p", i)] = lambda i=i, n_int=n_int: shrink(n_int, pilot.n_par[:, i])[0]
        pieces[("t", i)] = lambda i=i, n_int=n_int: shrink(pilot.rays[:, i], n_int * m[:, i - 1])[0]
    n_first = n_ints[0] if L else None
    for k in range(2, K_MODEL + 1) if L else ():
        # D(k): the covariance of two of k stratified children, from the pilot's independent
        # sibling pairs (renderer.tree_kernels.strata_pairs), pooled as S_1 is but without
        # borrowed hits (measured: the same predictions on both test scenes, for less time)
        pieces[("D", k)] = lambda k=k: shrink(pilot.pair_sum[:, k - 2], n_first)[0]
    # the hit-pooled (rare) ones take longest: first, so the threads finish together
    rare = {"S0_rare", *((x, i) for x in "SE" for i in range(1, L + 1))}
    order = sorted(pieces, key=lambda k: k not in rare)
    got = dict(zip(order, run_all([pieces[k] for k in order], threads_for(n, settings.threads))))

    def quietly(key: str, source: dict = got) -> np.ndarray:
        """A pooled piece, its quiet twin on the quiet cells (source: got, or the plain V_0's)."""
        return source[key] if quiet is None else np.where(quiet, source[key + "_quiet"], source[key])

    I, I_near = quietly("I"), quietly("I_near")
    I_low = np.minimum(np.minimum(I, I_near), own_upper_bound(samples))  # (np.minimum.reduce's order)
    t = np.empty((n, L + 1))
    t[:, 0] = got["t0"]
    S, E, p = (np.empty((n, L)) for _ in range(3))
    for i in range(1, L + 1):
        S[:, i - 1], E[:, i - 1], p[:, i - 1], t[:, i] = (got[(x, i)] for x in "SEpt")
    p = np.clip(p, 0.0, 1.0)
    # a level no ray reached still costs at least its own ray if the optimiser ever sends one
    t = np.where(t > 0, t, 1.0)

    # remove the pilot's own splitting (method.md (g)); floor where the correction overshoots
    Vs = S.copy()
    Vs[:, :-1] -= p[:, 1:] * S[:, 1:] / m[:, 1:]
    # (and at 0: a window's pooled sum is a difference of prefix sums, which rounds below 0 beside
    # large values: -4e10 against 2.5e29 under a sky of radiance 1e15, a numerics sweep, session 27,
    # and a negative variance made the plan's predicted error and error map NaN)
    Vs = np.maximum(Vs, np.maximum(settings.relative_floor * S, 0.0))
    # V_0 from the pixel's own (locally pooled) S_0 and S_1: one rare hit enters both and cancels
    # in the difference, whereas borrowed hits would enter only S_1 (or, from a neighbour that
    # sees the light itself, only S_0); the floor from the hit-pooled S_0, which one hit does
    # not dominate
    def plain_v0(got: dict) -> np.ndarray:
        S0 = quietly("S0", got)
        return np.maximum(S0 - p[:, 0] * got["S1_own"] / m[:, 0],
                          np.maximum(settings.relative_floor * np.minimum(S0, got["S0_rare"]), 0.0))

    class_cells = None
    if by_class:
        classes = classes() if callable(classes) else classes
        # the plain V_0's pieces were left out of the pooled ratios: made where they are needed
        plain = lambda: plain_v0({k: f() for k, f in v0_pieces.items()})  # noqa: E731
    else:
        plain = lambda: plain_v0(got)  # noqa: E731
    if by_class and classes is not None:
        V0 = class_pooled_v0(samples, pilot, p[:, 0], m[:, 0], classes, width, height, settings)
        class_cells = ~np.isnan(V0)
        if not class_cells.all():
            V0 = np.where(class_cells, V0, plain())
    else:  # (no classes, or a deferred that gave none)
        V0 = plain()
    all_zero = (samples.count > 0) & (samples.m2 == 0) & (samples.mean == 0)
    rule_of_three = 3.0 / np.maximum(count, 1.0) * quietly("local_second")
    V0 = np.where(all_zero, np.maximum(V0, rule_of_three), V0)
    # B(k) = -(k - 1) D(k) (a stratified pair's covariance is minus the between-cell variance
    # over k - 1). Not clipped at 0, although B >= 0: where the strata remove nothing the
    # estimates must average to 0, and clipped they would credit a reduction there (Cornell
    # 24^2, clipped: a 10% reduction predicted per pixel, median, where the strata removed 1%);
    # renderer.variance clips where it uses them
    B = None
    if L:
        B = np.empty((n, K_MODEL - 1))
        for k in range(2, K_MODEL + 1):
            B[:, k - 2] = -(k - 1.0) * got[("D", k)]
    dof = _effective_dof(count - 1.0, settings.camera_prior_samples)
    if class_cells is not None:
        # V_0 pooled over a surface's class window rests on its samples: what is left of the
        # estimate's noise is the levels below it (PilotSettings.class_dof); an edge class's
        # cells differ among themselves (how much a crease or outline varies), so theirs stays
        surface = class_cells & (np.asarray(classes) >= 0)
        dof = np.where(surface, np.maximum(dof, settings.class_dof), dof)
    stats = LevelStats(V0=V0, Vs=Vs, Hs=np.maximum(E, 0.0), p=p, t=t, I=I,
                       n_pilot=samples.count.astype(np.int64), all_zero=all_zero,
                       dof=dof,
                       I_low=I_low, hits=hits, B=B,
                       intersections=pilot.n_int[:, 1:].astype(np.int64))
    for name in ("V0", "Vs", "Hs", "p", "t", "I") + (("B",) if L else ()):
        if not all_finite(getattr(stats, name)):
            raise FloatingPointError(f"non-finite {name} from the pilot sums")
    return stats


def choose_levels(stats: LevelStats, share: float = 0.01, min_intersections: float = 50.0) -> int:
    """How many levels to model: stop where the rest carries no measurable variance.

    Image-wide (sum over pixels) unconditional variance of level i is P_i V_i*. L is the smallest
    level such that the levels below it together carry at most `share` of the image's total
    variance (at path-tracing rates), or the next level had fewer than `min_intersections`
    pilot intersections in the whole image (too little data to model it apart)."""
    P = running_product(stats.p)
    V = column_sums(P * stats.Vs)  # (numpy's (P * stats.Vs).sum(axis=0))
    total = float(stats.V0.sum() + V.sum())
    reached = column_sums(stats.intersections)
    for L in range(1, stats.levels):
        if V[L:].sum() <= share * total or reached[L] < min_intersections:
            return L
    return stats.levels
