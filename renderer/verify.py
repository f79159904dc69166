"""The verification round: the final samples' own spread checks the plan, and a top-up closes the gap.

The plan's variances come from a small pilot, and on some scenes they are low for the whole image
at once (gap_room: rare, long paths through a narrow gap give a pilot variance whose median is
below its mean, and the achieved relMSE was 1.3-1.4x the target). After the final stage each pixel
with N >= 2 samples has an unbiased variance estimate s^2 of its own. One image-wide ratio

    k = sum_q e_q s_q^2 / N_q  /  sum_q e_q var_pixel_q      (q: pixels with N_q >= 2)

says how far the measured error is from the predicted one, with e_q the pixel's weight in the
tolerance's error (1 / (I^2 + eps) for image_relmse, 1 / tau_q for the pixel modes, whose figure is
the mean over pixels of (error / target)^2). For image_relmse the measured side is per channel,
mean_c s_qc^2 / N_q / (I_qc^2 + eps), the project's relMSE, while the plan predicts the scalar
mean(RGB)'s: coloured noise (the Cornell box's red and green walls) has a per-channel relMSE above
the scalar's, and the round measures what the user's metric sees. The image's error is then
predicted as k times the plan's, and if that exceeds the target by more than `slack`, every
pixel gets its N scaled by

    f = k * predicted / target,    extra_p = N_p (f - 1) rounded stochastically,

which keeps the plan's allocation (the Lagrange shape of image_relmse) and divides each pixel's
variance by f. Stochastic rounding (up with probability the fraction, by a fixed sequence of
uniforms that knows nothing of the samples): most pixels of a sky-lit scene sit at N = 1 or 2,
where ceil() turned a 10% top-up into 50-100% (the high mountain at relMSE 4e-3 landed at 0.82).

Unbiased by construction: pixel p's extra samples use k computed WITHOUT pixel p's own final
samples (leave one out: p's terms are taken out of both sums, and its weight out of the plan's
figure, since pixel_relative's weights scale with the pixels' measured values). Its extra count
is then independent of its own samples, and the mean of N_p + extra_p independent samples, whose
number does not depend on their values, is unbiased. A stopping rule that looked at the pixel's
own samples would not be (a pixel that came out dark would get more samples, pulling its mean up).

One round only: the top-up's samples are not checked again, so the cost is bounded
(at most max_factor times the final stage) and the job ends.

image_relmse jobs run the final stage as the first of two rounds instead (VerifySettings.share of
the plan, renderer.reallocate): the round then allocates the rest pixel by pixel from what the
first round measured, not by one image-wide factor; so do pixel_relative jobs
(VerifySettings.relative_rounds, renderer.reallocate.resize_pixels), whose targets scale with
the pixel. This module's rule serves pixel_absolute (whose targets do not, so the samples a pixel
needs jump across edges, which a neighbourhood's measured spread would blur) and share = 1; a
pixel_absolute job in two rounds runs it on its first round (VerifySettings.absolute_rounds),
where the factor may also be below 1: the plan's N scaled down to what the first round measured,
never below that round itself.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .accum import SampleSums, pilot_arguments, relmse_per_sample
from .accum_kernels import pixel_values_into
from .budget import BudgetSettings, Plan, Tolerance
from .rng import fixed_uniforms
from .verify_kernels import extra_into, terms_into


# The top-up's stochastic rounding draws from this fixed sequence (one uniform per pixel): the
# same in every process, and independent of every sample, so the round stays unbiased.
ROUNDING_SEED = 0x7E51F1ED


@dataclass(frozen=True)
class VerifySettings:
    """enabled: run the round at all. slack: top up only when the predicted error exceeds the
    target by more than this fraction (a smaller miss is within the calibration the metric
    promises, and not worth a round trip). max_factor: cap on f, the scale of N (a cap on the
    round's cost: at most (max_factor - 1) times the final stage's samples). min_pixels: fewer
    pixels with a variance estimate than this and the round is skipped (k would be noise)."""

    enabled: bool = True
    slack: float = 0.05
    max_factor: float = 4.0
    min_pixels: int = 64
    # image_relmse only: the final stage renders this share of the plan, and the round allocates
    # the rest from what it measured (renderer.reallocate); 1.0 keeps the one-round rule above.
    # Measured (bench/two_round_study.py, efficiency in rays at equal relMSE over the one-round
    # product, 3-4 seeds): Cornell +11%, radiosity box +12%, low mountain +3%, gap_room +6%
    share: float = 0.5
    # ... and pixel_relative too, its second round sized pixel by pixel from the neighbours'
    # measured spread (renderer.reallocate.resize_pixels). The one-round rule only adds samples,
    # and pixel_relative's plan over-delivers by design (targets on a low bound of I, the Jensen
    # factor). Measured (64^2, gap_room 32^2; tolerances asking ~16 / ~64 samples in the median
    # pixel; mean over sized pixels of (error / target)^2 against a 2048-spp reference, 4-6 seeds;
    # median wall time), one round -> two: Cornell 0.73 / 0.85 -> 0.94 / 1.03 in 97 / 315 -> 87 /
    # 213 ms, radiosity box 0.71 / 0.75 -> 0.96 / 0.95 in 692 / 953 -> 646 / 804 ms, gap_room
    # 0.84 / 0.83 -> 0.96 / 0.87 in 82 / 143 -> 42 / 123 ms, low mountain 0.86 / 0.79 -> 0.95 /
    # 0.95 in 45 / 128 -> 40 / 106 ms, high mountain 0.84 / 0.85 -> 0.97 / 0.95 in 84 / 233 -> 83
    # / 203 ms. Not pixel_absolute: its targets do not scale with the pixel, so the samples a
    # pixel needs jump across edges and the neighbours' figure misleads (the same rule, the same
    # runs: Cornell 24-40% less time and the mountains 5-17%, but gap_room's mean (error /
    # target)^2 1.43-1.59 against 1.00-1.04, and the radiosity box 12% more time at ~16 samples)
    relative_rounds: bool = True
    # ... where the plan has at least this many camera samples per pixel on average: a small
    # final stage loses more to a second round of tasks than better allocation gives it back (low
    # mountain 128^2 at 1e-3, ~4 per pixel: 0.26x uniform's speed in two rounds, 0.28x in one;
    # Cornell at ~170 per pixel: 1.07x against 0.98x; bench/efficiency.py --share, same run).
    # Was 16; between 8 and 16 per pixel a single round over-delivered on the Cornell box, its
    # plan's variance a pilot's over-estimate (measured relMSE over the target, wall time to it,
    # two rounds / one, medians of 3-5 interleaved): Cornell 128^2 at 0.02 0.93 / 0.72 in 0.164 /
    # 0.173 s, 256^2 at 0.01 0.99 / 0.77 in 0.73 / 0.79 s, 512^2 at 0.01 0.98 / 0.74 in 2.78 /
    # 3.08 s; high mountain 128^2 at 4e-4 0.99 / 0.99 in 0.142 / 0.147 s; low mountain 4e-4 0.99
    # / 0.97 in 0.132 / 0.111 s (the one scene the second round cost time)
    min_mean_samples: float = 8.0
    # ... and pixel_absolute too, in its own form: the first round renders absolute_share of the
    # plan, and this module's one-round rule, run on that round (first_round_plan) over the sized
    # pixels alone (N > n_min: those at n_min have no target to meet, and their slack would let
    # the rest fall short), scales the plan's N by the measured factor, down to the first round
    # or up to max_factor; one factor for the image keeps the plan's per-pixel shape (the rule
    # by the neighbours' spread, which pixel_relative uses, misled at edges: see relative_rounds).
    # Where the round measures nothing the rest of the plan is rendered. Measured (session 32,
    # mean (error / target)^2 over the sized pixels from 6 seeds' spread): the QA sweep's 20
    # points 14 -> 15 of 20 in [0.7, 1.3], samples 10-35% fewer at every point a second round
    # ran (white_deep 0.69 -> 0.98 on 93 -> 65 samples a pixel, corridor 0.76 -> 0.78 on 156 ->
    # 110, the tiny light 1.00 -> 1.26 on 943 -> 824); the report's scenes at 128^2, time x
    # (error / target)^2: Cornell -16% / -7%, radiosity box -16% / -1%, low mountain -3% / -7%,
    # high mountain -4% / +3%, gap_room (32^2) -3% / 0% at its two tolerances. A first round of
    # half the plan took the QA sweep's coloured room to 1.42 (5 samples a pixel: a factor
    # measured on 2-3 samples a pixel reads low on heavy tails); 0.7 caps what it may take back.
    absolute_rounds: bool = True
    absolute_share: float = 0.7

    def share_for(self, mode: str) -> float:
        """The first round's share of the plan in a job of this tolerance mode."""
        return self.absolute_share if mode == "pixel_absolute" else self.share

    def __post_init__(self):
        if not (self.slack >= 0 and self.max_factor >= 1 and self.min_pixels >= 2 and 0 < self.share <= 1
                and 0 < self.absolute_share <= 1):
            raise ValueError("need slack >= 0, max_factor >= 1, min_pixels >= 2, 0 < share <= 1, "
                             "0 < absolute_share <= 1")


@dataclass(frozen=True)
class Verdict:
    """The round's outcome for the n pixels. first (n,) int64: the camera samples each pixel has
    from the final stage (the plan's N, or the first round's, renderer.reallocate); extra (n,)
    int64: camera samples to add to each pixel (sample indices first_p .. first_p + extra_p - 1
    of the final stream); ratio: k, measured over
    predicted error of the measurable pixels (nan when skipped); factor: f, the image's error
    corrected by k over the target (nan when skipped; above 1 the final stage fell short);
    pixels: how many pixels k was measured on."""

    first: np.ndarray
    extra: np.ndarray
    ratio: float
    factor: float
    pixels: int

    @property
    def samples(self) -> int:
        return int(self.extra.sum())

    def summary(self) -> dict:
        def num(x: float):
            return None if not np.isfinite(x) else round(float(x), 4)
        return {"measured_over_predicted": num(self.ratio), "factor": num(self.factor),
                "pixels_measured": self.pixels, "first_round_camera_samples": int(self.first.sum()),
                "extra_camera_samples": self.samples}


def error_weights(I: np.ndarray, plan: Plan, tol: Tolerance, budget: BudgetSettings,
                  value: np.ndarray | None = None) -> np.ndarray:
    """e_p (n,): the weight of pixel p's variance (squared radiance) in the tolerance's figure, so
    that mean_p e_p var_pixel_p is that figure: relMSE for image_relmse, (error / target)^2 for
    the pixel modes. I (n,): the plan's pixel values (LevelStats.I, the pooled pilot mean).
    value (n,): the pixel values pixel_relative's targets scale with, if better
    ones than the plan's are known (the plan sized its targets on a deliberately low bound of I,
    LevelStats.I_low, so measured against them a plan that meets the true targets looks short)."""
    if tol.mode == "image_relmse":
        return 1.0 / (I ** 2 + budget.relmse_eps)
    if tol.mode == "pixel_relative" and value is not None:
        with np.errstate(divide="ignore"):  # a target whose square underflows: weight inf, as 1/tau
            return 1.0 / (tol.value * np.maximum(value, budget.relative_floor)) ** 2
    return 1.0 / plan.tau


def pixel_values(pilot: SampleSums, final: SampleSums, pilot_pixels: np.ndarray | None = None) -> np.ndarray:
    """(n, 3) each pixel's mean over its pilot and final samples, per channel: the values the
    round's weights use. Not the image (the pilot is not in it), only weights of a pixel's own
    error term, which its own factor leaves out; with the pilot's samples a pixel at N = 1 or 2
    has a value not dominated by one sample's noise (1 / (I^2 + eps) of a noisy I is biased high).
    pilot_pixels: the ascending pixels pilot's rows hold, if not every pixel in image order (the
    sparse round's compact sums); the others' values are as with a pilot of zeros. One pass
    (accum_kernels.pixel_values_into; numpy's (pilot + final) / max(count, 1) made five
    whole-image temporaries, ~100 ms at 1024^2 on fresh memory)."""
    out = np.empty((final.count.shape[0], 3))
    pixel_values_into(np.ascontiguousarray(final.sum_rgb, np.float64), np.ascontiguousarray(final.count, np.int64),
                      *pilot_arguments(pilot, pilot_pixels, final.count.shape[0]), out)
    return out


def target_figure(tol: Tolerance) -> float:
    """What mean_p e_p var_pixel_p must not exceed: t for image_relmse, 1 for the pixel modes."""
    return tol.value if tol.mode == "image_relmse" else 1.0


def measured_terms(final: SampleSums, weight: np.ndarray, relmse_eps: float | None,
                   value_rgb: np.ndarray | None = None) -> np.ndarray:
    """(n,) each pixel's measured share of the error figure, variance of its mean times its weight:
    e_p s_p^2 / N_p (scalar), or with relmse_eps the per-channel relMSE mean_c s_pc^2 / N_p /
    (I_pc^2 + relmse_eps), I_pc = value_rgb (n, 3) (pixel_values; default the final mean)."""
    n = np.maximum(final.count, 1).astype(np.float64)
    if relmse_eps is None:
        return weight * final.variance() / n
    return relmse_per_sample(final, final.image() if value_rgb is None else value_rgb, relmse_eps) / n


def first_round_plan(plan: Plan, first: np.ndarray) -> Plan:
    """The plan as its first round of `first` (n,) camera samples a pixel: var_pixel at those
    counts, which verify checks a two-round pixel_absolute job's first round against."""
    n1 = np.maximum(first, 1)
    return replace(plan, N=np.asarray(first, np.int64), var_pixel=plan.var_pixel * plan.N / n1)


def verify(final: SampleSums, plan: Plan, weight: np.ndarray, target: float,
           budget: BudgetSettings, settings: VerifySettings = VerifySettings(),
           relmse_eps: float | None = None, value_rgb: np.ndarray | None = None,
           measured: np.ndarray | None = None, over: np.ndarray | None = None) -> Verdict:
    """The top-up of each pixel from the final stage's merged sums (n pixels, image order).

    weight: error_weights(...) (n,); target: target_figure(...); relmse_eps: measure the relMSE
    per channel with this epsilon (image_relmse), None for the scalar (pixel modes); value_rgb:
    (n, 3) the per-channel values its weights use (pixel_values); measured: (n,) each pixel's
    measured share from its own samples alone if given (else measured_terms); over: (n,) bool,
    the pixels the figure, k and the top-up are taken over (None: all; the rest keep N). Pure,
    deterministic: the farm's verification task and the local renderer get the same extra
    counts from the same sums."""
    n = plan.N.shape[0]
    none = Verdict(plan.N, np.zeros(n, np.int64), float("nan"), float("nan"), 0)
    if not settings.enabled or n == 0:
        return none
    var_pixel = np.ascontiguousarray(plan.var_pixel, np.float64)
    weight = np.ascontiguousarray(weight if over is None else np.where(over, weight, 0.0), np.float64)
    n_fig = n if over is None else int(np.count_nonzero(over))
    count = np.ascontiguousarray(final.count, np.int64)
    own, meas, pred = np.empty(n), np.empty(n), np.empty(n)
    if measured is None:  # the pixel modes': measured only where they can be checked at all
        e = np.where(np.isfinite(weight), weight, 0.0)
        m = int(((count >= 2) & (var_pixel > 0) & (e > 0)).sum())
        if m < settings.min_pixels:
            return Verdict(plan.N, none.extra, float("nan"), float("nan"), m)
        measured = measured_terms(final, e, relmse_eps, value_rgb)
    m = terms_into(weight, count, var_pixel, np.ascontiguousarray(measured, np.float64), own, meas, pred)
    if m < settings.min_pixels:
        return Verdict(plan.N, none.extra, float("nan"), float("nan"), m)
    M, P = float(meas.sum()), float(pred.sum())
    own_sum = float(np.sum(own))
    predicted = own_sum / n_fig  # the plan's own figure, from the pilot alone (np.mean's bytes)
    if not (P > 0 and predicted > 0 and target > 0):
        return Verdict(plan.N, none.extra, float("nan"), float("nan"), m)
    k = M / P
    f = k * predicted / target
    # leave one out: pixel p's factor without its own final samples (exact, per pixel:
    # verify_kernels.extra_into). Its own weight leaves the plan's figure too: pixel_relative's
    # weights scale with the measured values (error_weights), and with e_p in it a firefly in p
    # moved p's own count. Rounded stochastically by fixed uniforms (module docstring)
    extra = np.empty(n, np.int64)
    extra_into(M, P, own_sum, n_fig, meas, pred, own, var_pixel, np.ascontiguousarray(plan.N, np.int64),
               fixed_uniforms(ROUNDING_SEED, n), float(target), float(settings.max_factor),
               float(settings.slack), int(budget.n_max), extra)
    if over is not None:
        extra[~over] = 0
    return Verdict(plan.N, extra, float(k), float(f), m)
