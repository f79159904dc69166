"""From a tolerance to a render plan: rates and camera samples N per pixel (method.md (h)).

Every mode first turns the tolerance into a per-pixel variance target tau_p for the pixel mean
(squared pixel units), then N_p = ceil(Var[F]_p / tau_p), clamped to [n_min, n_max]:

  pixel_absolute  standard error of every pixel <= t:              tau = t^2
  pixel_relative  standard error <= t * max(I, relative_floor):    tau = (t max(I_hat, floor))^2
  image_relmse    expected relMSE = mean_p Var_p / (N_p (I_p^2 + eps)) <= t, at least total cost:
                  Lagrange gives N_p = sqrt(w_p / C_p) * sum_q sqrt(w_q C_q) / (n t),
                  w_p = Var_p / (I_p^2 + eps); pixels above n_max are fixed there and the rest
                  re-allocated (water-filling), and tau_p = Var_p / N_p.

relMSE scalarisation: the project's metric averages (I - ref)^2 / (ref^2 + 1e-2) over pixels *and
channels*; here the scalar mean(RGB) stands for all three channels (Var of the scalar over
I_scalar^2 + eps). For grey pixels with correlated channels that is exact; for uncorrelated
channel noise Var(mean) is down to a third of the per-channel variance, so per-channel relMSE can
be up to 3x the prediction on strongly coloured noise. Per-channel moments are not in SampleSums.

Hard case 4: where the tolerance needs fewer than n_min samples (Var/tau < n_min; with n_min = 1
this is Var/tau < 1), N is fixed at n_min and the rates are re-optimised to the least cost with
Var[F] <= n_min tau (renderer.rates.cheapest_rates) instead of sampling below the tolerance.
The same holds for every N that ceil() rounds up: at N = ceil(Var/tau) the pixel would deliver
Var / (N tau) of its target, as little as 1/2 at N = 2, so its rates are re-optimised to the
least cost with Var[F] <= N tau as well (the N = n_min rule is its case N = n_min). Measured
(32^2, pixel_absolute 0.05, 256 samples per pixel at the plan's rates): the surface pixels at
N > 1 delivered Var / (N tau) = 0.54 (low mountain) / 0.68 (Cornell) before, 0.70 / 0.83 after;
what is left below 1 is the Jensen factor's 1 / 1.26 (bench/prediction_terms.py).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Callable, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, field_validator

from renderer.dof_kernels import jensen_into
from renderer.pilot import LevelStats
from renderer.reduce_kernels import all_finite
from renderer.rates import (RateSettings, cheapest_rates, clamp_counts, optimal_rates,
                            tightened_rates)
from renderer.variance import cost, variance

Mode = Literal["pixel_absolute", "pixel_relative", "image_relmse"]
# fraction of its target a pixel must leave unused before its rates are re-optimised at fixed N:
# the search takes ~30 us per pixel (image_relmse, Cornell 128^2: plan 0.015 -> 0.54 s CPU for
# every pixel) and saves at most this fraction of the pixel's rays
REOPTIMISE_SLACK = 0.01
# rounds of strata_give_back: each takes back what the strata left of the last one's slack
STRATA_ROUNDS = 2


# The range of a job's floor (BudgetSettings.with_floor): its square must neither underflow to 0
# nor overflow with the variances it is added to (radiance is at most renderer.scene.MAX_RADIANCE)
MIN_FLOOR = 1e-100
MAX_FLOOR = 1e15

def check_floor(floor: float) -> None:
    """ValueError, saying the range, unless MIN_FLOOR <= floor <= MAX_FLOOR (NaN included): the
    one check of a job's floor, for the CLI (BudgetSettings.with_floor) and the API alike."""
    if not (MIN_FLOOR <= floor <= MAX_FLOOR):
        raise ValueError(f"floor must be in [{MIN_FLOOR:g}, {MAX_FLOOR:g}] (linear radiance), got {floor:.3g}")


# Above this a tolerance means nothing (radiance is at most renderer.scene.MAX_RADIANCE, so every
# pixel already gets n_min), and its square would overflow the budget's float arithmetic.
MAX_TOLERANCE = 1e30
# Below this a tolerance is out of every example scene's reach by 20 orders (at n_max), and the
# variance targets it makes (t^2, (t floor)^2: tau) and the verification's weights 1 / tau leave
# float64's range: tau was floored at the smallest float, and 1 / tau times a pixel's variance
# overflowed (`tolfarm render --tolerance 1e-300 --mode pixel_absolute` printed numpy's
# "overflow encountered in multiply" and reported its measured error as null; a bad-input sweep,
# session 34). At it the least tau, (t MIN_FLOOR)^2 = 1e-260, times the variance of radiance up to
# renderer.scene.MAX_RADIANCE (1e30) is still a float.
MIN_TOLERANCE = 1e-30


class Tolerance(BaseModel):
    """The requested error: `mode` (see module docstring) and its positive, finite `value`
    (pixel_absolute: a standard error in linear radiance; pixel_relative: a fraction;
    image_relmse: a relative MSE)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    mode: Mode
    value: float

    @field_validator("value")
    @classmethod
    def _positive_finite(cls, v: float) -> float:
        if not math.isfinite(v):
            raise ValueError(f"tolerance value must be a finite number, got {v}")
        if v <= 0:
            raise ValueError(f"tolerance value must be > 0 (a zero or negative error cannot be "
                             f"reached by Monte Carlo sampling), got {v}")
        if v < MIN_TOLERANCE:
            raise ValueError(f"tolerance value must be at least {MIN_TOLERANCE:.0e} (no smaller error is within "
                             f"reach of the cap of samples per pixel, nor of float arithmetic), got {v:.3g}")
        if v > MAX_TOLERANCE:
            raise ValueError(f"tolerance value must be at most {MAX_TOLERANCE:.0e} (any larger error is met by "
                             f"the minimum sample count), got {v:.3g}")
        return v


@dataclass(frozen=True)
class BudgetSettings:
    """n_min, n_max: clamp of N (camera samples per pixel, int64). relative_floor: floor on the
    pixel value in pixel_relative (linear radiance; 0.1 = sqrt of the relMSE epsilon, so both
    relative modes stop being relative below the same brightness). relmse_eps: the relMSE
    metric's epsilon (squared radiance)."""

    n_min: int = 1
    n_max: int = 1 << 20
    relative_floor: float = 0.1
    relmse_eps: float = 1e-2
    jensen: bool = True  # correct N for the pilot's noise: E[Var / Var_hat] > 1 (jensen_factor)

    @classmethod
    def with_floor(cls, floor: float, **kw) -> "BudgetSettings":
        """Settings whose relative modes stop being relative below `floor` (linear radiance):
        relative_floor = floor and relmse_eps = floor^2, as the defaults 0.1 and 1e-2 are.

        Why a job sets it: the defaults assume display-referred pixel values of order 1. A scene
        in physical units (a light of 1e4) is brighter by its scale everywhere, and then pixels
        the defaults would floor (at ~1e-3 of the image's light) ask for their full relative
        error: the room of a numerics sweep planned 65x the camera samples with its light 10x
        brighter, 5000x with it 1e3x (pixel_relative 0.5, 16^2). Scaled with the scene, the floor
        plans the same samples at any scale."""
        check_floor(floor)
        return cls(relative_floor=float(floor), relmse_eps=float(floor) ** 2, **kw)

    def __post_init__(self):
        if not (1 <= self.n_min <= self.n_max <= np.iinfo(np.int64).max // 2):
            raise ValueError(f"need 1 <= n_min <= n_max, got [{self.n_min}, {self.n_max}]")
        if not (self.relative_floor > 0 and self.relmse_eps > 0):
            raise ValueError("relative_floor and relmse_eps must be positive")


@dataclass(frozen=True)
class Plan:
    """What to render, and what it is predicted to achieve; n pixels, L levels.

    rates (n, L) split/RR rates; N (n,) int64 camera samples; tau (n,) variance target of each
    pixel mean; var_sample (n,) predicted Var[F] of one camera sample; var_pixel (n,) expected
    variance of the pixel mean, c Var[F] / N with c = jensen_factor (squared radiance); cost_sample (n,) expected rays per camera
    sample; total_rays: sum N * cost_sample; n_at_min / n_at_max: pixels whose N was clamped;
    rate_clamps: (pixel, level) rates on r_min / r_max and pixels on the breadth cap;
    n_reoptimised: pixels whose rates were lowered at fixed N (hard case 4, and the slack ceil()
    leaves) and kept; predicted_error:
    the image's error in the tolerance's mode (pixel_absolute: max standard error;
    pixel_relative: max standard error / max(I, floor); image_relmse: mean relMSE).
    """

    rates: np.ndarray
    N: np.ndarray
    tau: np.ndarray
    var_sample: np.ndarray
    var_pixel: np.ndarray
    cost_sample: np.ndarray
    total_rays: float
    n_at_min: int
    n_at_max: int
    n_reoptimised: int
    rate_clamps: dict = field(default_factory=dict)
    mode: str = ""
    predicted_error: float = 0.0


def relmse_weights(stats: LevelStats, var: np.ndarray, eps: float) -> np.ndarray:
    """w_p = Var_p / (I_p^2 + eps): a camera sample's contribution to the pixel's relMSE."""
    return var / (stats.I ** 2 + eps)


def allocate_relmse(w: np.ndarray, c: np.ndarray, target: float, n_max: int) -> np.ndarray:
    """Continuous N_p (n,) minimising sum N_p c_p with mean_p w_p / N_p = target, N_p <= n_max.

    Lagrange: N_p proportional to sqrt(w_p / c_p); pixels that would exceed n_max are fixed there
    and the remaining error budget is re-allocated over the others until none exceeds."""
    n = w.size
    N = np.zeros(n)
    capped = np.zeros(n, dtype=bool)
    live = w > 0
    for _ in range(n + 1):
        budget = n * target - np.sum(w[capped] / n_max)
        free = live & ~capped
        if budget <= 0:
            N[free] = n_max
            capped |= free
            break
        wf, cf = w[free], c[free]  # (gathered once: each boolean index ~5-10 us at 4096 pixels)
        with np.errstate(over="ignore"):  # a target near the underflow: N inf, capped at n_max next
            scale = np.sum(np.sqrt(wf * cf)) / budget
            N[free] = np.sqrt(wf / cf) * scale
        over = free & (N > n_max)
        if not over.any():
            break
        capped |= over
        N[capped] = n_max
    return N


def relative_scale(stats: LevelStats, budget: BudgetSettings) -> np.ndarray:
    """max(I, relative_floor) per pixel (n,), what pixel_relative's t multiplies; I is the lowest of
    the pixel's pooled pilot mean, its neighbourhood's, and what its own samples allow, where the
    pilot gives them (LevelStats.I_low)."""
    I = stats.I if stats.I_low is None else stats.I_low
    return np.maximum(I, budget.relative_floor)


def variance_targets(stats: LevelStats, tol: Tolerance, var: np.ndarray, c: np.ndarray,
                     budget: BudgetSettings) -> np.ndarray:
    """tau_p (n,): the variance each pixel mean may have, from the tolerance's mode."""
    n = stats.V0.size
    if tol.mode == "pixel_absolute":
        return np.full(n, tol.value ** 2)
    if tol.mode == "pixel_relative":
        return (tol.value * relative_scale(stats, budget)) ** 2
    w = relmse_weights(stats, var, budget.relmse_eps)
    N = allocate_relmse(w, c, tol.value, budget.n_max)
    # a pixel with nothing to measure gets the average share of the error budget
    share = tol.value * (stats.I ** 2 + budget.relmse_eps)
    return np.where(N > 0, var / np.where(N > 0, N, 1.0), share)


def predicted_error(stats: LevelStats, tol: Tolerance, var_pixel: np.ndarray,
                    budget: BudgetSettings) -> float:
    """The image's predicted error in the tolerance's own units (see Plan.predicted_error)."""
    if var_pixel.size == 0:
        return 0.0
    if tol.mode == "pixel_absolute":
        return float(np.sqrt(var_pixel.max()))
    if tol.mode == "pixel_relative":
        return float(np.max(np.sqrt(var_pixel) / relative_scale(stats, budget)))
    return float(np.mean(relmse_weights(stats, var_pixel, budget.relmse_eps)))


def jensen_factor(stats: LevelStats) -> np.ndarray:
    """c_p (n,) >= 1: E[Var / Var_hat] for a variance estimate with stats.dof degrees of freedom.

    N = Var_hat / tau meets the tolerance only on average over Var_hat's noise if that noise is
    symmetric in 1 / Var_hat, and it is not (Jensen; hard case 6): for a chi-square estimate
    with nu dof, E[Var / Var_hat] = nu / (nu - 2). An 8-sample pilot shrunk toward its 3 x 3
    neighbours has nu ~ 11.6, c ~ 1.21; with no dof information (or exact moments) c = 1.
    Below nu = 4 the factor is capped at 2 (the formula diverges at nu = 2)."""
    if stats.dof is None:
        return np.ones_like(stats.V0)
    nu = np.asarray(stats.dof, np.float64)
    if nu.ndim == 1:  # (one kernel pass, the same bytes)
        out = np.empty(nu.shape[0])
        jensen_into(np.ascontiguousarray(nu), out)
        return out
    with np.errstate(divide="ignore", invalid="ignore"):
        c = np.where(nu > 4.0, nu / (nu - 2.0), 2.0)
    return np.where(np.isinf(nu), 1.0, c)


def samples_for(var: np.ndarray, tau: np.ndarray, budget: BudgetSettings) -> np.ndarray:
    """N = clamp(ceil(Var / tau), n_min, n_max) as int64, safe for Var/tau beyond int64."""
    with np.errstate(over="ignore"):  # beyond float64: clipped to n_max below
        need = np.ceil(var / tau)
    return np.clip(need, budget.n_min, budget.n_max).astype(np.int64)


def strata_give_back(stats: LevelStats, rates: np.ndarray, var: np.ndarray, target: np.ndarray,
                     jf: np.ndarray, where: np.ndarray, rate_settings: RateSettings,
                     rounds: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(rates (n, L), var (n,)) with the slack the strata leave spent too, in the pixels `where`
    (n,) bool: the searches at fixed N (cheapest_rates where low, tightened_rates elsewhere in
    slack) meet their targets for independent children, and the stratified children then
    deliver less variance than the target by the strata's credit, Var_indep - Var_strata at
    those rates. Each round tightens the rates again with that credit added to the target, and
    keeps the new rates only where their stratified variance (var: Jensen factor in, as target)
    still meets the target, so no pixel needs more samples for it. Measured: the low mountain at
    128^2, image_relmse 4e-3 (N = n_min in most pixels), achieved relMSE over the target 0.78
    without it (the report, ed15bb7). Only the pixels `where` are computed (their rows of stats):
    plan asks it for hard case 4's alone (why there)."""
    idx = np.flatnonzero(where)
    if idx.size == 0:
        return rates, var
    # their rows of what the searches and variance read (until session 33 all 14 of LevelStats'),
    # by take: numpy's fancy index of an (n, L) array's rows went row by row (~20 us each of the
    # low mountain's 2440 pixels at 128^2; take ~2, the same values)
    take = lambda a: a.take(idx, axis=0)  # noqa: E731
    sub = SimpleNamespace(**{name: take(getattr(stats, name)) for name in ("V0", "Vs", "Hs", "p", "t")},
                          B=None if stats.B is None else take(stats.B))
    r, v = take(rates), var[idx]
    t, j = target[idx], jf[idx]
    for _ in range(STRATA_ROUNDS if rounds is None else rounds):
        indep = variance(sub.V0, sub.Vs, sub.Hs, sub.p, r)
        credit = indep - v / j
        room = (v < t * (1.0 - REOPTIMISE_SLACK)) & (credit > 0)
        if not room.any():
            break
        # the credit is a small slack (~10-20% of the target): tightening, not the full search
        # (Cornell 1024^2, pixel_relative 0.05: 58k pixels at n_min, 0.54 s with cheapest_rates)
        new = tightened_rates(sub, np.where(room, t / j + credit, 0.0), r, rate_settings)
        v_new = variance(sub.V0, sub.Vs, sub.Hs, sub.p, new, sub.B) * j
        ok = room & (v_new <= t)
        r = np.where(ok[:, None], new, r)
        v = np.where(ok, v_new, v)
    rates, var = rates.copy(), var.copy()
    rates[idx], var[idx] = r, v
    return rates, var


def _priced_zero_variance(stats: LevelStats, tolerance: Tolerance, rates: np.ndarray, var: np.ndarray,
                          c: np.ndarray, jf: np.ndarray, budget: BudgetSettings,
                          rate_settings: RateSettings) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rates, var, c) with the image_relmse pixels that have no variance at their Var*C rates
    moved first to the cheapest rates within the average share of the error, t (I^2 + eps).

    Why: such a pixel has relMSE weight 0, so the allocation gives it no part of the budget; its
    target is then that share, and the fixed-N search spent it on roulette after the budget was
    spread over the other pixels: counted twice. The room at max_depth 2, 16^2, relMSE 0.5
    (45 pixels whose stratified first-bounce split removed all their variance) planned a
    predicted 0.571 (a numerics sweep, session 27). Moved first, their variance has a weight
    like any other pixel's and the allocation counts it. Pixels with no variance at any rate
    (the sky) keep their rates, weight and share, which they never spend."""
    zero = var == 0
    if not zero.any():
        return rates, var, c
    share = tolerance.value * (stats.I ** 2 + budget.relmse_eps)
    moved = cheapest_rates(stats, np.where(zero, share, 0.0) / jf, rates, rate_settings)
    v_moved = variance(stats.V0, stats.Vs, stats.Hs, stats.p, moved, stats.B) * jf
    take = zero & np.any(moved != rates, axis=1)  # L = 0: none (nothing to move)
    rates = np.where(take[:, None], moved, rates)
    var = np.where(take, v_moved, var)
    return rates, var, cost(stats.t, stats.p, rates)


def plan(stats: LevelStats, tolerance: Tolerance, rate_settings: RateSettings = RateSettings(),
         budget: BudgetSettings = BudgetSettings(),
         resized: Callable[[np.ndarray], bool] | None = None) -> Plan:
    """Rates and N for every pixel so that the image meets `tolerance` at least predicted cost.

    resized(N): whether a second round sizes these N again from the final samples
    (renderer.reallocate; renderer.job.second_round_for): such a plan's N is not the final word,
    so the slack ceil() leaves is not spent on lowering the rates (the search's time bought
    nothing: Cornell 512^2 at relMSE 0.01, scheduling 0.67 -> 0.47 s, final rays 3.00e7 ->
    2.95e7 at the same achieved error, median of 3). None: N is final."""
    rates = optimal_rates(stats, rate_settings)
    # the variance N is sized for: the prediction times the pilot-noise correction
    jf = jensen_factor(stats) if budget.jensen else np.ones_like(stats.V0)
    var = variance(stats.V0, stats.Vs, stats.Hs, stats.p, rates, stats.B) * jf
    c = cost(stats.t, stats.p, rates)
    if tolerance.mode == "image_relmse":
        rates, var, c = _priced_zero_variance(stats, tolerance, rates, var, c, jf, budget, rate_settings)
    # a tolerance so small that its square underflows still asks for n_max, not 0/0
    tau = np.maximum(variance_targets(stats, tolerance, var, c, budget), np.finfo(float).tiny)
    # hard case 4: fewer than n_min samples would do; fix N = n_min and buy cheaper rates. The
    # same for the slack ceil() leaves at any N: N fixed, rates lowered to Var = N tau
    low = var < budget.n_min * tau
    with np.errstate(over="ignore"):
        above_max = np.ceil(var / tau) > budget.n_max
    N = samples_for(var, tau, budget)
    if tolerance.mode == "image_relmse":  # allocate_relmse capped these: var / tau is n_max exactly
        above_max |= N >= budget.n_max
    # below 1% of slack (N >= 100 always) the search costs more scheduling time than it saves
    slack = var < N * tau * (1.0 - REOPTIMISE_SLACK)
    if resized is not None and resized(N):
        slack &= low  # only hard case 4's N = n_min: the rest of the slack is the second round's
    lowered = np.zeros(N.shape, bool)  # the pixels whose rates the searches at fixed N changed
    if slack.any():
        # at n_min the slack can be orders of magnitude (the full search); above it ceil() left
        # less than half the target (tightening alone)
        start, start_var = rates, var
        rates = cheapest_rates(stats, np.where(low, N * tau, 0.0) / jf, rates, rate_settings)
        rates = tightened_rates(stats, np.where(slack & ~low, N * tau, 0.0) / jf, rates,
                                rate_settings)
        var = variance(stats.V0, stats.Vs, stats.Hs, stats.p, rates, stats.B) * jf
        if stats.B is not None:
            # the searches meet the targets for independent children; where the pilot's estimate
            # of what the strata remove came out negative (its noise, as unbiased estimates must)
            # the stratified variance at their rates is above N tau, while at the start rates N
            # was sized for it: those pixels keep the start rates rather than take a sample more
            # for rates that saved less. 128^2, 40 seeds, time x error: the low mountain at 1e-3
            # -3.6% (final rays 256.1k -> 248.5k, achieved / requested 0.887 -> 0.874), at 4e-3
            # -2.5% (90.6k -> 84.7k; 0.868 -> 0.862); the high mountain at 1e-3 -2.4% (top-ups in
            # 43% -> 20% of the jobs)
            over = var > N * tau
            rates = np.where(over[:, None], start, rates)
            var = np.where(over, start_var, var)
            # image_relmse: at hard case 4's N = n_min alone. Above it (N rounded up) the slack
            # is small, and the rates the give-back lowered there cost more error than they
            # saved rays: the low mountain at 128^2, relMSE 1e-3 (40 seeds), achieved / requested
            # 0.935 -> 0.887 at 20.9 against 21.1 ms (time x error -6%; 8e-4 -7%, the high
            # mountain at 1e-3 -2.4%); at 4e-3 (most pixels at n_min) 0.868 either way. The
            # pixel modes, whose promise is each pixel's, keep it wherever there is slack
            where = slack & low if tolerance.mode == "image_relmse" else slack
            rates, var = strata_give_back(stats, rates, var, N * tau, jf, where, rate_settings)
            # a guard: every pixel now meets N tau but where N is clamped at n_max (samples_for
            # keeps it there)
            N = np.maximum(N, samples_for(var, tau, budget))
        lowered = slack & np.any(rates != start, axis=1)
        c = cost(stats.t, stats.p, rates)
    var_pixel = var / N
    result = Plan(
        rates=rates, N=N, tau=tau, var_sample=var / jf, var_pixel=var_pixel, cost_sample=c,
        total_rays=float(np.sum(N * c)),
        n_at_min=int(np.sum(low)), n_at_max=int(np.sum(above_max)),
        n_reoptimised=int(np.sum(lowered & (var > 0))),
        rate_clamps=clamp_counts(rates, rate_settings, c), mode=tolerance.mode,
        predicted_error=predicted_error(stats, tolerance, var_pixel, budget))
    for name in ("rates", "tau", "var_sample", "var_pixel", "cost_sample"):
        if not all_finite(getattr(result, name)):
            raise FloatingPointError(f"non-finite {name} in the plan")
    return result
