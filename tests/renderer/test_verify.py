"""The verification round (renderer.verify): its verdict, its leave-one-out independence, and that
the topped-up image stays unbiased (a z-test over many seeds on synthetic heavy-tailed samples)."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import example_scene
from renderer.accum import SampleSums
from renderer.budget import BudgetSettings, Plan, Tolerance
from renderer.job import JobSettings, check
from renderer.local import render_to_tolerance
from renderer.verify import VerifySettings, verify


def make_plan(N: np.ndarray, var_pixel: np.ndarray) -> Plan:
    n = N.shape[0]
    return Plan(rates=np.ones((n, 1)), N=N.astype(np.int64), tau=var_pixel.copy(), var_sample=var_pixel * N,
                var_pixel=var_pixel, cost_sample=np.full(n, 3.0), total_rays=float(3 * N.sum()),
                n_at_min=0, n_at_max=0, n_reoptimised=0)


def sums_of(x: np.ndarray) -> SampleSums:
    """SampleSums of samples x (n, k), grey (all channels equal)."""
    n, k = x.shape
    mean = x.mean(axis=1)
    odd = x[:, 1::2]  # samples 1, 3, 5, ... (SampleSums.halves)
    return SampleSums(sum_rgb=np.repeat(x.sum(axis=1)[:, None], 3, 1),
                      sum2_rgb=np.repeat((x ** 2).sum(axis=1)[:, None], 3, 1), count=np.full(n, k, np.int64),
                      mean=mean, m2=((x - mean[:, None]) ** 2).sum(axis=1), rays=np.full(n, 3 * k, np.int64),
                      odd_sum_rgb=np.repeat(odd.sum(axis=1)[:, None], 3, 1),
                      odd_sum2_rgb=np.repeat((odd ** 2).sum(axis=1)[:, None], 3, 1),
                      odd_count=np.full(n, odd.shape[1], np.int64))


def heavy(rng, mu: np.ndarray, k: int) -> np.ndarray:
    """(n, k) samples with means mu and a heavy tail: mu * lognormal(0, 1) / e^(1/2)."""
    return mu[:, None] * rng.lognormal(0.0, 1.0, (mu.shape[0], k)) / np.exp(0.5)


SIGMA2 = np.exp(1.0) - 1.0  # variance of lognormal(0, 1) / e^(1/2)


def setup(n=256, N=4, under=2.0):
    """Pixels whose plan predicts 1 / under of the true variance; target = the plan's own figure."""
    mu = np.linspace(0.2, 2.0, n)
    Ns = np.full(n, N)
    true_var_pixel = mu ** 2 * SIGMA2 / N
    plan = make_plan(Ns, true_var_pixel / under)
    weight = 1.0 / (mu ** 2 + 1e-2)
    target = float(np.mean(weight * plan.var_pixel))
    return mu, plan, weight, target


def _verify_numpy(final, plan, weight, target, budget, settings, measured):
    """verify's extra counts in its numpy form (before renderer.verify_kernels): the oracle."""
    from renderer.rng import fixed_uniforms
    from renderer.verify import ROUNDING_SEED

    n = plan.N.shape[0]
    e = np.where(np.isfinite(weight), weight, 0.0)
    measurable = (final.count >= 2) & (plan.var_pixel > 0) & (e > 0)
    meas = np.where(measurable, measured, 0.0)
    pred = np.where(measurable, e * plan.var_pixel, 0.0)
    M, P = float(meas.sum()), float(pred.sum())
    predicted = float(np.mean(e * plan.var_pixel))
    k = M / P
    with np.errstate(divide="ignore", invalid="ignore"):
        k_p = (M - meas) / (P - pred)
    own = e * plan.var_pixel
    predicted_p = (float(np.sum(own)) - own) / max(n - 1, 1)
    f_p = np.where(np.isfinite(k_p) & (P - pred > 0), k_p, 0.0) * predicted_p / target
    f_p = np.minimum(f_p, settings.max_factor)
    grow = (f_p > 1.0 + settings.slack) & (plan.var_pixel > 0)
    u = fixed_uniforms(ROUNDING_SEED, n)
    extra = np.where(grow, np.floor(plan.N * (f_p - 1.0) + u), 0.0)
    extra = np.minimum(extra, np.maximum(budget.n_max - plan.N, 0)).astype(np.int64)
    return extra, k, k * predicted / target


@pytest.mark.parametrize("seed", range(6))
def test_the_per_pixel_kernels_give_the_numpy_forms_bytes(seed):
    """verify's per-pixel passes (renderer.verify_kernels) against its numpy form: the same extra
    counts and figures to the bit, on pixels with NaN and infinite weights, no variance, fewer
    than 2 samples, a pixel alone carrying the measured sum, and counts near n_max."""
    rng = np.random.default_rng(seed)
    n = 500
    N = rng.integers(1, 9, n)
    var_pixel = rng.lognormal(0.0, 2.0, n) * (rng.random(n) > 0.1)
    plan = make_plan(N, var_pixel)
    weight = rng.lognormal(0.0, 1.0, n)
    weight[rng.integers(0, n, 10)] = np.nan
    weight[rng.integers(0, n, 10)] = np.inf
    final = sums_of(rng.lognormal(0.0, 1.0, (n, 8)))
    final.count[:] = np.where(rng.random(n) < 0.1, 1, N)
    measured = rng.lognormal(0.0, 1.5, n) * var_pixel * 1.7
    measured[7] = 1e6 * measured.max()  # one pixel alone above the rest (leave one out: k_p small there)
    budget = BudgetSettings(n_max=int(N.max()) + 2)
    settings = VerifySettings(min_pixels=4)
    target = float(np.mean(np.where(np.isfinite(weight), weight, 0.0) * var_pixel)) / rng.uniform(0.5, 3.0)
    got = verify(final, plan, weight, target, budget, settings, measured=measured)
    extra, k, f = _verify_numpy(final, plan, weight, target, budget, settings, measured)
    assert np.array_equal(got.extra, extra) and got.extra.dtype == np.int64
    assert got.ratio == k and got.factor == f
    assert extra.any()


def test_an_under_predicted_plan_is_topped_up_by_the_measured_ratio():
    rng = np.random.default_rng(1)
    mu, plan, weight, target = setup(under=2.0)
    v = verify(sums_of(heavy(rng, mu, 4)), plan, weight, target, BudgetSettings())
    assert 1.6 < v.ratio < 2.4 and v.factor == pytest.approx(v.ratio)  # target = the plan's figure
    assert v.pixels == 256
    # N scaled by f (leave one out moves f a little per pixel): extra = ceil((f - 1) N)
    assert 0.95 * (v.factor - 1) * 4 * 256 < v.samples <= ((v.factor - 1) * 4 * 1.05 + 1) * 256
    assert np.all(v.extra >= 0) and v.extra.dtype == np.int64


def test_no_top_up_when_the_plan_holds_or_cannot_be_checked():
    rng = np.random.default_rng(2)
    mu, plan, weight, target = setup(under=1.0 / 1.5)  # the plan over-predicts: nothing to add
    v = verify(sums_of(heavy(rng, mu, 4)), plan, weight, target, BudgetSettings())
    assert v.ratio < 1 and v.samples == 0
    mu, plan, weight, target = setup(under=2.0)
    one = sums_of(heavy(rng, mu, 1))  # one sample per pixel: no variance to measure
    v = verify(one, plan, weight, target, BudgetSettings())
    assert v.samples == 0 and v.pixels == 0 and np.isnan(v.ratio)
    off = verify(sums_of(heavy(rng, mu, 4)), plan, weight, target, BudgetSettings(), VerifySettings(enabled=False))
    assert off.samples == 0
    assert verify(SampleSums.zeros(0), make_plan(np.zeros(0), np.zeros(0)), np.zeros(0), 1.0,
                  BudgetSettings()).samples == 0


@pytest.mark.parametrize("under", [0.5, 2.0])
def test_pixel_absolutes_second_round_scales_the_rest_of_the_plan_over_its_sized_pixels(under):
    """pixel_absolute in two rounds (VerifySettings.absolute_rounds): the first round is
    absolute_share of the plan, and the plan's N is then scaled by what that round measured over
    the sized pixels alone. A plan that predicts twice the true variance renders its first round
    only (0.7 N: a 2x over-prediction cannot be taken back further); one that predicts half of
    it is topped up to ~2 N. The pixels at n_min (here with no variance at all, half the image)
    neither lend their slack to the figure nor get samples."""
    from renderer.reallocate import first_round
    from renderer.verify import first_round_plan
    rng = np.random.default_rng(8)
    n, N = 512, 40
    sized = np.arange(n) < n // 2
    Ns = np.where(sized, N, 1)
    true_var = np.where(sized, 0.04, 0.0)  # variance of one sample
    plan = make_plan(Ns, np.where(sized, true_var / under / N, 1e-3))
    settings = VerifySettings()
    first = first_round(plan.N, settings.absolute_share)
    assert abs(first[sized].mean() / N - 0.7) < 0.05 and np.array_equal(first[~sized], Ns[~sized])
    x = np.zeros((n, int(first.max())))
    x[sized] = 1.0 + 0.2 * rng.standard_normal((int(sized.sum()), x.shape[1]))
    sums = SampleSums.zeros(n)
    for c in np.unique(first):  # each pixel's first round, stochastically rounded from 0.7 x 40
        rows = np.flatnonzero(first == c)
        sums.merge_into(rows, sums_of(x[rows, :c]))
    v = verify(sums, first_round_plan(plan, first), 1.0 / plan.tau, 1.0, BudgetSettings(), settings,
               over=sized)
    total = first + v.extra
    assert np.all(v.extra[~sized] == 0)
    if under < 1:
        assert v.samples == 0 and 0.4 < v.ratio < 0.6
    else:
        assert 1.7 < v.ratio < 2.3 and 1.8 * N < total[sized].mean() < 2.2 * N


def test_the_top_up_is_capped_by_max_factor_and_n_max():
    rng = np.random.default_rng(3)
    mu, plan, weight, target = setup(under=50.0)
    v = verify(sums_of(heavy(rng, mu, 4)), plan, weight, target, BudgetSettings(), VerifySettings(max_factor=3.0))
    assert v.factor > 10 and v.extra.max() <= 2 * 4
    v = verify(sums_of(heavy(rng, mu, 4)), plan, weight, target, BudgetSettings(n_max=6))
    assert v.extra.max() <= 2


def test_a_pixels_extra_samples_do_not_depend_on_its_own_samples():
    """The leave-one-out property that makes the round unbiased: change one pixel's final samples
    as much as you like, its own extra count stays; the others' move."""
    rng = np.random.default_rng(4)
    mu, plan, weight, target = setup(n=100, under=1.3)
    x = heavy(rng, mu, 4)
    base = verify(sums_of(x), plan, weight, target, BudgetSettings())
    for p in (0, 37, 99):
        y = x.copy()
        y[p] *= 40.0  # a firefly in pixel p
        moved = verify(sums_of(y), plan, weight, target, BudgetSettings())
        assert moved.extra[p] == base.extra[p]
        assert moved.ratio > base.ratio and moved.samples > base.samples


def test_own_samples_stay_out_where_the_weights_come_from_the_values():
    """pixel_relative's weights scale with the measured pixel values (error_weights), its own
    among them: its weight must leave the plan's figure with its terms (with it in, 104 of these
    300 darkened or brightened pixels moved their own count)."""
    rng = np.random.default_rng(4)
    mu, plan, _, _ = setup(n=100, under=1.3)
    x = heavy(rng, mu, 4)

    def weights(s):
        return 1.0 / (0.05 * np.maximum(s.image().mean(axis=1), 0.1)) ** 2

    def run(x):
        s = sums_of(x)
        # a target the round tops up to ~1.6x: neither nothing nor the max_factor cap
        return verify(s, plan, weights(s), 0.17 * float(np.mean(weights(s0) * plan.var_pixel)), BudgetSettings())
    s0 = sums_of(x)
    base = run(x)
    assert 1.3 < base.factor < 2.0 and base.samples > 0
    for p in range(100):
        for f in (0.0, 40.0, 1e3):
            y = x.copy()
            y[p] *= f
            assert run(y).extra[p] == base.extra[p], (p, f)


def _topped_up_means(rule, seeds: int) -> np.ndarray:
    """(seeds, n) pixel means after the round, `rule(sums, plan, weight, target) -> extra (n,)`."""
    mu, plan, weight, target = setup(n=64, N=4, under=2.0)
    out = []
    for s in range(seeds):
        rng = np.random.default_rng(1000 + s)
        x = heavy(rng, mu, 4)
        extra = rule(sums_of(x), plan, weight, target)
        more = heavy(rng, mu, int(extra.max(initial=0)))
        mask = np.arange(more.shape[1])[None, :] < extra[:, None]
        out.append((x.sum(axis=1) + (more * mask).sum(axis=1)) / (4 + extra))
    return np.asarray(out), mu


def z_of(means: np.ndarray, mu: np.ndarray) -> float:
    """z of the average over seeds and pixels of (mean - mu) / mu."""
    rel = (means - mu) / mu
    per_seed = rel.mean(axis=1)
    return float(per_seed.mean() / (per_seed.std(ddof=1) / np.sqrt(per_seed.size)))


def test_the_topped_up_image_is_unbiased_and_the_z_test_catches_a_rule_that_is_not():
    def loo(sums, plan, weight, target):
        return verify(sums, plan, weight, target, BudgetSettings(), VerifySettings(min_pixels=8)).extra

    def own_variance(sums, plan, weight, target):  # tops up the pixels that came out noisy: biased
        s2 = sums.variance()
        return np.where(s2 > np.median(s2), 4, 0).astype(np.int64)

    means, mu = _topped_up_means(loo, 3000)
    assert abs(z_of(means, mu)) < 4.0
    biased, mu = _topped_up_means(own_variance, 3000)
    assert abs(z_of(biased, mu)) > 6.0  # the same test has the power to see the bias it guards against


def test_a_real_render_checks_its_plan_and_merges_the_top_up():
    """Cornell 24^2 at image_relmse: the local renderer runs the round; the image has the plan's
    samples plus the verdict's, and the summary reports it."""
    scene = example_scene("cornell", 24)
    job = JobSettings(tolerance=Tolerance(mode="image_relmse", value=4e-3), verify=VerifySettings(slack=0.0))
    res = render_to_tolerance(scene, job, seed=3)
    v = res.verdict
    assert v.pixels > 0 and np.isfinite(v.ratio) and 0.3 < v.ratio < 3.0
    assert np.array_equal(res.out.samples.ravel(), v.first + v.extra)
    assert (v.first <= res.schedule.plan.N).all() and v.first.sum() < 0.6 * res.schedule.plan.N.sum()  # two rounds
    assert res.summary["verify"]["extra_camera_samples"] == v.samples
    assert np.all(np.isfinite(res.out.image))
    off = render_to_tolerance(scene, JobSettings(tolerance=job.tolerance, verify=VerifySettings(enabled=False)),
                              seed=3)
    assert np.array_equal(off.out.samples.ravel(), off.schedule.plan.N) and off.verdict.samples == 0
    # the verdict is a pure function of the final samples: recomputed from the final stage alone
    if v.samples:
        again = check(_final_only(res), res.pilot, res.schedule.plan, res.schedule.I, job, 24, 24)
        assert np.array_equal(again.extra, v.extra)


def _final_only(res) -> SampleSums:
    """Re-render the final stage's own tasks to recover its sums (before the top-up)."""
    from renderer.job import final_tasks
    from renderer.tasks import merge_results, run_tasks
    W = H = 24
    scene = example_scene("cornell", 24)
    tasks = final_tasks(res.schedule.plan, W, H, JobSettings(tolerance=Tolerance(mode="image_relmse", value=4e-3)))
    return merge_results(W * H, tasks, run_tasks(scene, tasks, seed=3))[0]


def test_image_relmse_is_measured_per_channel():
    """Independent noise in the three channels: the scalar mean(RGB)'s variance is a third of each
    channel's, and the project's relMSE is per channel, so the round measures 3x the scalar."""
    rng = np.random.default_rng(5)
    n, k = 400, 6
    mu = np.linspace(0.5, 1.5, n)
    x = mu[:, None, None] * (1 + 0.5 * rng.standard_normal((n, k, 3)))  # (pixel, sample, channel)
    f = x.mean(axis=2)
    sums = SampleSums(sum_rgb=x.sum(axis=1), sum2_rgb=(x ** 2).sum(axis=1), count=np.full(n, k, np.int64),
                      mean=f.mean(axis=1), m2=((f - f.mean(axis=1, keepdims=True)) ** 2).sum(axis=1),
                      rays=np.full(n, k, np.int64), odd_sum_rgb=x[:, 1::2].sum(axis=1),
                      odd_sum2_rgb=(x[:, 1::2] ** 2).sum(axis=1), odd_count=np.full(n, k // 2, np.int64))
    assert np.allclose(sums.variance_rgb(), x.var(axis=1, ddof=1))
    eps = 1e-2
    true_scalar = (0.5 * mu) ** 2 / 3 / k  # variance of the scalar pixel mean
    plan = make_plan(np.full(n, k), true_scalar)
    weight = 1.0 / (mu ** 2 + eps)
    target = float(np.mean(weight * plan.var_pixel))
    scalar = verify(sums, plan, weight, target, BudgetSettings())
    channels = verify(sums, plan, weight, target, BudgetSettings(), relmse_eps=eps)
    assert 0.8 < scalar.ratio < 1.25
    assert 2.4 < channels.ratio < 3.6 and channels.samples > 0


def _scaled(sums: SampleSums, p: int, f: float) -> SampleSums:
    """A copy of sums with every sample of pixel p multiplied by f."""
    out = SampleSums(**{k: v.copy() for k, v in vars(sums).items()})
    for name, power in (("sum_rgb", 1), ("sum2_rgb", 2), ("mean", 1), ("m2", 2), ("odd_sum_rgb", 1),
                        ("odd_sum2_rgb", 2)):
        getattr(out, name)[p] *= f ** power
    return out


@pytest.mark.parametrize("mode,value,absolute_rounds", [("image_relmse", 4e-3, True), ("pixel_relative", 0.05, True),
                                                        ("pixel_absolute", 0.01, True), ("pixel_absolute", 0.01, False)])
def test_a_real_jobs_round_never_sizes_a_pixel_by_its_own_samples(mode, value, absolute_rounds):
    """The property both rounds rest on, through renderer.job.check as the local renderer and the
    farm call it, on a real render (Cornell 24^2): darken a pixel's final samples to 0 or make
    them a firefly, and its own extra count stays (a leak through the weights or the multipliers
    would move it; two were found this way)."""
    from renderer.job import final_tasks, schedule, two_rounds
    from renderer.pilot_rounds import pilot_tasks
    from renderer.tasks import merge_results, run_tasks
    W = H = 24
    scene = example_scene("cornell", W)
    job = JobSettings(tolerance=Tolerance(mode=mode, value=value),
                      verify=VerifySettings(slack=0.0, absolute_rounds=absolute_rounds))
    pt = pilot_tasks(W, H, job)
    psums, tree = merge_results(W * H, pt, run_tasks(scene, pt, seed=5), levels=len(job.pilot_rates))
    sched = schedule(psums, tree, W, H, job)
    ft = final_tasks(sched.plan, W, H, job)
    fsums, _ = merge_results(W * H, ft, run_tasks(scene, ft, seed=5))
    base = check(fsums, psums, sched.plan, sched.I, job, W, H)
    assert base.samples > 0, "the round must top something up for the test to mean anything"
    assert two_rounds(sched.plan, job) == absolute_rounds  # each rule of the round
    moved = 0
    for p in np.random.default_rng(0).choice(W * H, 48, replace=False).tolist() + [0, W - 1, W * H - 1]:
        for f in (0.0, 30.0):
            v = check(_scaled(fsums, p, f), psums, sched.plan, sched.I, job, W, H)
            assert v.extra[p] == base.extra[p], (p, f)
            moved += int(not np.array_equal(v.extra, base.extra))
    assert moved > 0  # the perturbations do reach the other pixels' counts


def test_the_one_round_image_relmse_figure_measured_across_halves_reads_true_on_heavy_tails():
    """A pixel's variance and its value from the same few heavy-tailed samples are correlated (one
    bright sample raises both), so the relMSE from its own samples reads low; measured across its
    halves (reallocate.measured_relmse, which renderer.job.check hands the one-round round since
    session 28) it reads much nearer the plan's true ratio, 1 (the cap on its over-reading,
    CROSS_CAP, keeps it a little under on lognormal tails). 6 samples a pixel (3 a half), a plan
    that predicts the true variance; seeds 0-7: own 0.50-0.52, halves 0.87-0.92."""
    from renderer.reallocate import measured_relmse

    rng = np.random.default_rng(11)
    n, k, eps = 4000, 6, 1e-2
    mu = np.linspace(0.05, 1.0, n)
    sums = sums_of(heavy(rng, mu, k))
    plan = make_plan(np.full(n, k), mu ** 2 * SIGMA2 / k)
    weight = 1.0 / (mu ** 2 + eps)
    target = float(np.mean(weight * plan.var_pixel))
    value = sums.image()
    own = verify(sums, plan, weight, target, BudgetSettings(), relmse_eps=eps, value_rgb=value)
    cross = measured_relmse(sums, SampleSums.zeros(n), value, eps) / k
    halves = verify(sums, plan, weight, target, BudgetSettings(), relmse_eps=eps, value_rgb=value, measured=cross)
    assert own.ratio < 0.6, own.ratio
    assert 0.8 < halves.ratio < 1.2, halves.ratio


def test_a_tolerance_whose_targets_leave_float64_is_refused_and_the_least_one_is_measured(recwarn):
    """A tolerance of 1e-300 was taken: its variance target t^2 underflowed, the plan floored it
    at the smallest float, and the round's weight 1 / tau times a pixel's variance overflowed
    (numpy's "overflow encountered in multiply" on the terminal, the measured ratio reported as
    null; pixel_relative's "invalid value"). It is refused now, and at the least tolerance taken,
    renderer.budget.MIN_TOLERANCE, every mode's round measures a finite ratio without a warning
    (Cornell 16^2, n_max 64 so the capped plan stays small)."""
    from renderer.budget import MIN_TOLERANCE

    for value in (1e-300, MIN_TOLERANCE / 2):
        with pytest.raises(ValueError, match=r"tolerance value must be at least 1e-30"):
            Tolerance(mode="pixel_absolute", value=value)
    scene = example_scene("cornell", 16)
    for mode in ("pixel_absolute", "pixel_relative", "image_relmse"):
        job = JobSettings(tolerance=Tolerance(mode=mode, value=MIN_TOLERANCE), budget=BudgetSettings(n_max=64))
        res = render_to_tolerance(scene, job, seed=0)
        assert np.isfinite(res.verdict.ratio) and res.summary["verify"]["measured_over_predicted"] is not None, mode
        assert np.all(np.isfinite(res.out.image)) and np.all(res.out.samples == 64), mode
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)], [str(w.message) for w in recwarn]
