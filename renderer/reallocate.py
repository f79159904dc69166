"""image_relmse in two rounds: the final stage renders half the plan, the rest goes where the first
half measured the error to be.

The plan sizes each pixel's N from a 4-8 sample pilot, and that is where the method loses most
(bench/efficiency_model.py, Cornell 64^2 at 1e-3: the pilot's rates with the exact N would give
1.31x uniform in rays, the pilot's N gives 1.08x). After a first round of about half the plan's
samples every pixel has tens to hundreds of final samples, and the second round is allocated from
them:

    u_q    = mean_c s_qc^2 / (I_qc^2 + eps)    pixel q's measured relMSE per camera sample
                                               (measured_relmse: across its two halves)
    pred_q = var_sample_q / (I_q^2 + eps)      the same, as the plan predicted it from the pilot
    window_p = mean of u_q over p's 3 x 3 neighbours q != p (those with >= 2 samples)
    ratio_p  = pred_p * window_p / (mean of pred_q over the same q)
    est_p    = sqrt(window_p * ratio_p)

window_p is the neighbours' measured error (smooth where the pilot was noisy), ratio_p keeps the
pilot's per-pixel shape at the neighbours' measured level (sharp where the image is), and their
geometric mean beat either alone on every scene tried (bench/two_round_study.py). Each pixel is
then topped up to N_p = max(N1_p, lambda sqrt(est_p / C_p)) (Lagrange, C_p the plan's rays per
camera sample), lambda solved so that the image's error, mean_q u_q / N_q, meets the target.

Unbiased by construction: pixel p's extra count must not depend on its own samples. est_p uses
only its neighbours; lambda is solved on the pixels of the other checkerboard colour
((x + y) mod 2), with their own u_q (an unbiased predictor of their error, since their own counts
do not depend on their samples either) and their est_q taken over pixels of their own colour
alone (SAME_COLOUR: p is an edge neighbour of four of them), so p's samples enter nothing that
sizes p. Rounding is stochastic from a fixed sequence of uniforms; the pilot is not in the image.
pixel_relative jobs take the same two rounds, each pixel sized to its own target (resize_pixels).
"""
from __future__ import annotations

import functools

import numpy as np

from .accum import SampleSums, pilot_arguments
from .accum_kernels import cross_relmse_into
from .budget import BudgetSettings, Plan
from .reallocate_kernels import estimates_into, first_round_into, mean_error, solve_lambda_kernel, topped_up_into
from .rng import fixed_uniforms
from .workpool import run_all, threads_for

# Fixed uniform sequences (one per pixel) for the first round's size and the top-up's rounding:
# the same in every process, independent of every sample.
FIRST_SEED = 0x2F1257
TOPUP_SEED = 0x70BB0E


def first_round(N: np.ndarray, share: float) -> np.ndarray:
    """N1 (n,) int64: the first round's camera samples, about share x N (stochastic rounding),
    at least min(N, FIRST_LEAST), so that a pixel's relMSE can be measured across its halves."""
    out = np.empty(N.shape[0], np.int64)
    first_round_into(np.ascontiguousarray(N, np.int64), float(share), FIRST_LEAST,
                     fixed_uniforms(FIRST_SEED, N.shape[0]), out)
    return out


# The window of a pixel's estimate: its 3 x 3 neighbours, itself left out. SAME_COLOUR: the window
# of the other colour's estimates in the lambda solve (reallocate), eight pixels of their own
# checkerboard colour at distance <= 2, as many as NEIGHBOURS so that the two are as noisy: the
# four diagonals alone made lambda ask for more samples than the target needs (relMSE over the
# target, 12-16 seeds, the same first rounds: Cornell 64^2 at 1e-3 0.93 / radiosity box 0.98 /
# low mountain 64^2 at 2e-4 0.94 / gap_room 32^2 at 2e-3 0.92; these eight 1.00 / 1.01 / 0.98
# / 0.96, as the eight neighbours did, at the same efficiency within 0.3%)
NEIGHBOURS = tuple((dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0))
SAME_COLOUR = ((-1, -1), (-1, 1), (1, -1), (1, 1), (-2, 0), (2, 0), (0, -2), (0, 2))


def neighbour_mean(u: np.ndarray, ok: np.ndarray, width: int, height: int,
                   offsets: tuple = NEIGHBOURS) -> tuple[np.ndarray, np.ndarray]:
    """(n,) the mean of u over each pixel's neighbours at `offsets` ((dy, dx), |d| <= 2) where
    ok, and (n,) how many neighbours counted (image order, clipped at the edges)."""
    U = np.pad(np.where(ok, u, 0.0).reshape(height, width), 2)
    C = np.pad(ok.astype(np.float64).reshape(height, width), 2)
    su, sc = np.zeros((height, width)), np.zeros((height, width))
    for dy, dx in offsets:
        su += U[2 + dy:2 + dy + height, 2 + dx:2 + dx + width]
        sc += C[2 + dy:2 + dy + height, 2 + dx:2 + dx + width]
    return (su / np.maximum(sc, 1.0)).ravel(), sc.ravel()


def estimates(u: np.ndarray, pred: np.ndarray, ok: np.ndarray, width: int, height: int,
              offsets: tuple = NEIGHBOURS) -> np.ndarray:
    """est_p (n,) >= 0 from the neighbours' (at offsets) measured u and the plan's pred (module
    docstring); the plan's own prediction where no neighbour was measured. In numbers: w and b
    the means of u and pred over the neighbours where ok (neighbour_mean), window = w and ratio =
    pred w / b where any counted (ratio = pred where b = 0), est = sqrt(window ratio); computed
    in one pass (reallocate_kernels.estimates_into, the same bytes)."""
    out = np.empty(u.shape[0])
    estimates_into(np.ascontiguousarray(u, np.float64), np.ascontiguousarray(pred, np.float64),
                   np.ascontiguousarray(ok, np.bool_), int(width), int(height),
                   np.asarray(offsets, np.int64).reshape(-1, 2), out)
    return out


# Degrees of freedom of the neighbours' estimate in the error map's variance (measured_var_sample):
# the pixel's own sample variance, c - 1 of them, is shrunk toward it. Measured (image_relmse 1e-3,
# the map's relMSE, mean_p (var_p / c_p) / (I_p^2 + eps), over the relMSE from the spread of 6-8
# seeds; mean z^2 of the seeds' errors over the map): Cornell 64^2 1.01-1.11 / 1.12, low mountain
# 64^2 1.01-1.12 / 1.05, radiosity box 48^2 0.84-1.83 / 1.06 (its spread is itself that noisy:
# the own variance alone gave 0.79-1.69), against 1.01-1.36 / 1.06, 1.03-1.13 / 0.96 and
# 0.96-2.2 / 1.05 at 8; the own variance alone gave mean z^2 37 on the mountain (2-4 samples a
# pixel, some all alike), the neighbours' estimate alone up to 3.5x and 20x the relMSE (a firefly,
# the light's rim), and the plan's variance 1.3-1.9x and 10-20x.
MAP_PRIOR_DOF = 2.0


def measured_var_sample(final: SampleSums, plan: Plan, I: np.ndarray, width: int, height: int,
                        eps: float) -> np.ndarray:
    """(n,) each pixel's variance of one camera sample's scalar (radiance^2) after the two rounds:
    its own final samples' variance (c - 1 degrees of freedom) shrunk toward `estimates` on the
    scalar relMSE per sample around it (neighbours with >= 2 samples, the plan's shape) times
    I_p^2 + eps, worth MAP_PRIOR_DOF; that estimate alone where c < 2. The error map of a job in
    two rounds: its N was sized from its first round's measurements, and the plan's var_pixel over
    the samples a pixel got overstated the image's relMSE 1.3-20x (the pixels the pilot
    over-estimated got fewer samples; the radiosity box's light rim)."""
    w = I ** 2 + eps
    ok = final.count >= 2
    own = final.variance()
    pred = plan.var_sample / w
    u = np.where(ok, own / w, pred)
    prior = estimates(u, pred, ok, width, height) * w
    dof = np.maximum(final.count - 1, 0).astype(np.float64)
    return (dof * own + MAP_PRIOR_DOF * prior) / (dof + MAP_PRIOR_DOF)


# Samples each half needs before a pixel's relMSE is measured across its halves: a value from
# two heavy-tailed samples reads low often enough that 1 / (value^2 + eps) over-states the error
# (lognormal samples, 2 a half and no pilot: 0.52x the target reached, tests/renderer/
# test_reallocate.py); from 3 on, with the pilot's samples in the value, it did not.
MIN_HALF = 3
# ... and at most this many times the pixel's own figure: across the halves it reads high where
# the other half missed a rare sample (its value ~0; 8 samples of a spike 1 in 10: 82x the truth
# uncapped, 1.08x capped; lognormal(0, 1) 1.85x / 1.02x; exponential 1.74x / 1.40x)
CROSS_CAP = 2.0
# A first round gives a pixel at least min(N, this) samples: enough for MIN_HALF in each half.
# With 2 (the rule before session 28) a plan of ~9 samples a pixel left most pixels 4-5 in the
# first round, measured on their own samples, which read low (the QA sweep's untuned scenes,
# image_relmse at ~7-11 samples a pixel, 6 seeds: tiny light 1.39x the tolerance -> 1.06x, 25
# small lights 1.26 -> 1.04, window 1.18 -> 1.09, coloured room without NEE 1.26 -> 1.12, time x
# achieved error 3-11% lower); on the report's scenes (Cornell 4e-3 / 2e-3, radiosity box 4e-3,
# gap_room 2e-3, mountains 2e-4 / 4e-4 at 128^2) time x achieved error within -0.5% .. +2%
FIRST_LEAST = 2 * MIN_HALF


def measured_relmse(final: SampleSums, pilot: SampleSums, value_rgb: np.ndarray, eps: float,
                    pilot_pixels: np.ndarray | None = None) -> np.ndarray:
    """(n,) u_q, each pixel's relMSE per camera sample, mean_c s_qc^2 / (I_qc^2 + eps), from its
    first-round samples (0 where it has fewer than 2).

    A pixel's variance and its value measured on the same samples are correlated (one bright
    sample raises both), and at ~8 samples a pixel the ratio read low: Cornell 256^2 at relMSE
    0.01 achieved 1.21-1.24x the target (against Mitsuba's reference), 1.075x with the
    reference's value in the ratio. So where both halves of its samples (even and odd sample
    index, SampleSums.halves) have MIN_HALF or more, each half's variance is divided by the value
    of the other half and the pilot's samples (independent of it), the two averaged and capped at
    CROSS_CAP x the own figure (1.10x the target then); elsewhere the own figure, the pixel's
    variance over its value over pilot and final samples (value_rgb, renderer.verify.pixel_values).
    pilot_pixels: the ascending pixels the pilot's rows hold, if not every pixel in image order
    (the sparse round's compact sums)."""
    out = np.empty(final.count.shape[0])
    cross_relmse_into(*(np.ascontiguousarray(a) for a in (
        final.sum_rgb, final.sum2_rgb, final.count, final.odd_sum_rgb, final.odd_sum2_rgb, final.odd_count)),
        *pilot_arguments(pilot, pilot_pixels, final.count.shape[0]), float(eps), MIN_HALF, CROSS_CAP,
        np.ascontiguousarray(value_rgb, np.float64), out)
    return out


def solve_lambda(u: np.ndarray, N1: np.ndarray, g: np.ndarray, target: float) -> float:
    """lambda >= 0 with mean(u / max(N1, lambda g)) = target, or 0 if N1 already meets it
    (Newton's steps on a decreasing function, from above, to ~1e-13 relative; u, N1, g (m,))."""
    return float(solve_lambda_kernel(np.ascontiguousarray(u, np.float64), np.ascontiguousarray(N1, np.float64),
                                     np.ascontiguousarray(g, np.float64), float(target)))


@functools.lru_cache(maxsize=4)
def checkerboard(width: int, height: int) -> np.ndarray:
    """(width * height,) int8, read-only: each pixel's checkerboard colour, (x + y) % 2. Made once
    per image size: its integer passes over the image took 10-80 ms at 1024^2 on fresh memory."""
    y, x = np.divmod(np.arange(width * height, dtype=np.int64), width)
    out = ((x + y) % 2).astype(np.int8)
    out.flags.writeable = False
    return out


def reallocate(final: SampleSums, pilot: SampleSums, N1: np.ndarray, plan: Plan, I: np.ndarray,
               value_rgb: np.ndarray, width: int, height: int, target: float, budget: BudgetSettings,
               max_factor: float, pilot_pixels: np.ndarray | None = None,
               measured: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """(extra (n,) int64, predicted): the second round's camera samples per pixel (indices N1_p ..
    N1_p + extra_p - 1 of the final stream) and the image relMSE the two rounds are predicted to
    reach (the mean of both colours' own figure).

    final: the first round's merged sums (image order); pilot: the pilot's (measured_relmse; in
    image order, or on the ascending pixels pilot_pixels);
    N1: its counts (first_round); I (n,): the plan's pixel values (LevelStats.I); value_rgb
    (n, 3): the per-channel values the weights use (renderer.verify.pixel_values); a pixel never
    gets more than max_factor x its planned N in all, nor budget.n_max. measured: the pixels'
    measured_relmse if the caller has it (renderer.job.check), else made here."""
    eps = budget.relmse_eps
    count = final.count
    ok = count >= 2
    pred = plan.var_sample / (I ** 2 + eps)
    if measured is None:
        measured = measured_relmse(final, pilot, value_rgb, eps, pilot_pixels)
    u = np.where(ok, measured, pred)
    cost = np.maximum(plan.cost_sample, 1.0)
    colour = checkerboard(width, height)

    def solve(c: int) -> tuple[float, float | None]:
        # pixels of colour c are sized from the other colour's data only: its u, and g from
        # estimates over its own colour's pixels (SAME_COLOUR), since an edge neighbour of theirs
        # is of colour c (with all eight, a firefly there moved lambda, and that pixel's count)
        other = colour != c
        g_o = np.sqrt(estimates(u, pred, ok & other, width, height, SAME_COLOUR)[other] / cost[other])
        u_o, n_o = u[other], N1[other].astype(np.float64)
        lam_c = solve_lambda(u_o, n_o, g_o, target)
        # the figure lambda was solved for, by the solver's own sum
        return lam_c, (float(mean_error(u_o, n_o, g_o, lam_c)) if u_o.size else None)

    # the colours are independent: on two threads from MIN_PARALLEL_PIXELS (1024^2: check 320 ->
    # 228 ms; with every pixel's estimate as a third piece 235-272), the same bytes on either
    solved = run_all([lambda: solve(0), lambda: solve(1)], threads_for(N1.shape[0], None))
    g = np.sqrt(estimates(u, pred, ok, width, height) / cost)
    lam = np.array([solved[0][0], solved[1][0]])
    reached = [r for _, r in solved if r is not None]
    extra = topped_up(lam[colour] * g, N1, plan, budget, max_factor)
    return extra, float(np.mean(reached)) if reached else 0.0


def topped_up(wanted: np.ndarray, N1: np.ndarray, plan: Plan, budget: BudgetSettings,
              max_factor: float) -> np.ndarray:
    """extra (n,) int64: the second round's camera samples for `wanted` (n,) samples in all per
    pixel (real-valued, inf allowed), rounded stochastically from the fixed TOPUP_SEED sequence,
    at least the N1 a pixel has, at most max_factor x its planned N and budget.n_max."""
    out = np.empty(N1.shape[0], np.int64)
    topped_up_into(np.ascontiguousarray(wanted, np.float64), np.ascontiguousarray(N1, np.int64),
                   np.ascontiguousarray(plan.N, np.int64), fixed_uniforms(TOPUP_SEED, N1.shape[0]),
                   float(max_factor), float(budget.n_max), out)
    return out


def resize_pixels(final: SampleSums, N1: np.ndarray, plan: Plan, width: int, height: int,
                  budget: BudgetSettings, max_factor: float) -> np.ndarray:
    """extra (n,) int64: the second round of a pixel_relative job, each pixel topped up to the
    camera samples its target tau_p (Plan.tau) asks for, est_p / tau_p samples with est_p from
    its neighbours' measured variance per sample and the plan's shape (`estimates`, on the
    variance over tau: samples needed, which the relative targets make as smooth across the image
    as image_relmse's relMSE), at least N1_p, at most max_factor x its planned N and n_max.

    Unbiased as reallocate is: est_p rests on the neighbours' samples and the plan (the pilot),
    tau on the pilot; no multiplier couples the pixels. final: the first round's merged sums.
    Each pixel meets its target on average over the neighbours' noise only where that noise is
    moderate: first rounds of 16 heavy-tailed samples (lognormal(0, 1)) left the mean (error /
    target)^2 at 1.2-1.5 (lognormal(0, 0.5): 1.02-1.10; tests/renderer/test_reallocate.py). On
    the example scenes it was 0.87-1.03 (VerifySettings.relative_rounds)"""
    ok = final.count >= 2
    tau = np.maximum(plan.tau, np.finfo(float).tiny)
    with np.errstate(over="ignore"):
        pred = plan.var_sample / tau
        u = np.where(ok, final.variance() / tau, pred)
    with np.errstate(over="ignore", invalid="ignore"):  # a tolerance whose square underflows
        need = estimates(u, pred, ok, width, height)
    # ... makes u and pred overflow, and inf / inf a NaN: such a pixel needs everything (the cap)
    return topped_up(np.where(np.isnan(need), np.inf, need), N1, plan, budget, max_factor)
