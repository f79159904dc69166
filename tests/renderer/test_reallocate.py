"""The second round of an image_relmse job (renderer.reallocate): its allocation meets the target
from what the first round measured, a pixel's count never depends on its own samples, and the
image stays unbiased (a z-test over many seeds on synthetic heavy-tailed samples)."""
from __future__ import annotations

import numpy as np
import pytest

from renderer.accum import SampleSums
from renderer.budget import BudgetSettings
from renderer.pilot import LevelStats
from renderer.reallocate import first_round, reallocate, resize_pixels, solve_lambda
from renderer.reallocate_kernels import _bisect_lambda, mean_error

from test_verify import SIGMA2, heavy, make_plan, sums_of, z_of

W = H = 16
EPS = BudgetSettings().relmse_eps


def stats_of(mu: np.ndarray) -> LevelStats:
    n = mu.shape[0]
    z = np.zeros(n)
    return LevelStats(V0=z, Vs=np.zeros((n, 1)), Hs=np.zeros((n, 1)), p=np.ones((n, 1)), t=np.ones((n, 2)),
                      I=mu, n_pilot=np.full(n, 4, np.int64), all_zero=np.zeros(n, bool),
                      intersections=np.zeros((n, 1), np.int64))


def scene(under: np.ndarray | float = 1.0, N: int = 8):
    """A 16 x 16 image whose true per-sample variance is mu^2 SIGMA2 (mu a gradient plus a bright
    square) and whose plan predicts `under` times less; target = what the plan promised."""
    y, x = np.divmod(np.arange(W * H), W)
    mu = 0.3 + 0.05 * x + np.where((abs(x - 8) < 3) & (abs(y - 8) < 3), 2.0, 0.0)
    Ns = np.full(W * H, N)
    plan = make_plan(Ns, mu ** 2 * SIGMA2 / N / under)
    target = float(np.mean(plan.var_pixel / (mu ** 2 + EPS)))
    return mu.astype(np.float64), plan, target


def second_round(x: np.ndarray, mu: np.ndarray, plan, target: float, max_factor: float = 4.0):
    sums = sums_of(x)
    value = np.repeat(mu[:, None], 3, axis=1)
    return reallocate(sums, SampleSums.zeros(mu.shape[0]), np.full(mu.shape[0], x.shape[1], np.int64), plan,
                      stats_of(mu).I, value, W, H,
                      target, BudgetSettings(), max_factor)


def test_first_round_is_about_a_share_and_enough_for_both_halves():
    from renderer.reallocate import FIRST_LEAST, MIN_HALF

    assert FIRST_LEAST == 2 * MIN_HALF
    N = np.array([0, 1, 2, 3, 7, 10, 101, 1000])
    n1 = first_round(N, 0.5)
    assert n1.dtype == np.int64 and n1[0] == 0 and n1[1] == 1 and n1[2] == 2 and n1[3] == 3 and (n1 <= N).all()
    assert n1[4] == 6 and n1[5] >= 6  # at least FIRST_LEAST where the plan has that many
    assert abs(int(n1[-1]) - 500) <= 1 and abs(int(n1[-2]) - 50) <= 1
    assert np.array_equal(first_round(N, 0.5), n1)  # a fixed sequence: the same in every process
    assert np.array_equal(first_round(N, 1.0), N)


def test_the_rounding_kernels_give_the_numpy_expressions_bytes():
    """first_round and topped_up (one numba pass each) against the numpy expressions they
    replaced, with N of 0, 1, 2, wanted samples below N1, above the cap and infinite."""
    from types import SimpleNamespace

    from renderer.reallocate import FIRST_SEED, TOPUP_SEED, topped_up
    from renderer.rng import fixed_uniforms

    rng = np.random.default_rng(4)
    n = 50000
    N = rng.integers(0, 400, n)
    N[:6] = [0, 1, 2, 3, 0, 1]
    for share in (0.5, 0.3, 1.0):
        u = fixed_uniforms(FIRST_SEED, n)
        n1 = np.floor(share * N + u)
        want = np.where(N > 0, np.minimum(np.maximum(n1, np.minimum(N, 6)), N), 0).astype(np.int64)
        assert first_round(N, share).tobytes() == want.tobytes()
    N1 = first_round(N, 0.5)
    wanted = rng.lognormal(4.0, 1.5, n)
    wanted[:8] = [np.inf, 0.0, 1e300, 0.4, 3.0, np.inf, 2.5, 1e6]
    budget = BudgetSettings()
    for max_factor in (4.0, 1.0, 1e9):
        jitter = fixed_uniforms(TOPUP_SEED, n)
        with np.errstate(over="ignore"):
            total = np.maximum(N1, np.floor(wanted + jitter))
        cap = np.minimum(np.maximum(max_factor * N, N1), budget.n_max)
        want = np.clip(np.minimum(total, cap) - N1, 0, None).astype(np.int64)
        assert topped_up(wanted, N1, SimpleNamespace(N=N), budget, max_factor).tobytes() == want.tobytes()


def test_lambda_meets_the_target_and_is_zero_when_the_first_round_already_does():
    u, N1, g = np.array([1.0, 4.0, 9.0]), np.array([2, 2, 2]), np.array([1.0, 2.0, 3.0])
    lam = solve_lambda(u, N1, g, 0.5)
    assert np.mean(u / np.maximum(N1, lam * g)) == pytest.approx(0.5, rel=1e-9)
    assert solve_lambda(u, N1, g, 10.0) == 0.0 and solve_lambda(u[:0], N1[:0], g[:0], 1.0) == 0.0


def test_lambdas_newton_steps_meet_the_target_at_the_bisections_root():
    """Newton's steps (reallocate_kernels.solve_lambda_kernel) against the bisection they
    replaced, on 2000 random problems with zero u, zero N1 and zero g among them: the same
    zeros, the target met, the same lambda to 1e-11; out of reach, both give the bisection's."""
    rng = np.random.default_rng(7)
    checked = 0
    for _ in range(2000):
        m = int(rng.integers(1, 60))
        u = rng.lognormal(0, 2, m) * (rng.random(m) < 0.8)
        N1 = rng.integers(0, 5, m).astype(np.float64)
        g = rng.lognormal(0, 1, m) * (rng.random(m) < 0.9)
        target = float(rng.lognormal(-2, 2))
        lam, ref = solve_lambda(u, N1, g, target), _bisect_lambda(u, N1, g, target)
        if mean_error(u, N1, g, 0.0) <= target:
            assert lam == 0.0
        elif ref >= 1e299:
            assert lam == ref
        else:
            assert mean_error(u, N1, g, lam) <= target
            assert lam == pytest.approx(ref, rel=1e-11)
            checked += 1
    assert checked > 500


def test_an_under_predicted_image_gets_what_it_measured():
    """The plan predicted half the variance: the first round (half of N) measures it, and the
    second tops the image up to the target: about 4x the first round in all, more where mu is
    bright only through the weights, none of it NaN."""
    rng = np.random.default_rng(1)
    mu, plan, target = scene(under=2.0)
    x = heavy(rng, mu, 4)
    extra, reached = second_round(x, mu, plan, target)
    assert extra.dtype == np.int64 and (extra >= 0).all()
    assert reached == pytest.approx(target, rel=1e-6)
    total = 4 + extra
    achieved = np.mean(mu ** 2 * SIGMA2 / total / (mu ** 2 + EPS))  # the true error of the two rounds
    assert 0.7 < achieved / target < 1.3
    assert 3.0 < total.mean() / 4 < 5.5
    over = second_round(x, mu, plan, target * 10)[0]  # a loose target the first round meets: nothing
    assert over.sum() == 0


def test_the_top_up_is_capped_by_max_factor():
    rng = np.random.default_rng(3)
    mu, plan, target = scene(under=50.0)
    extra, _ = second_round(heavy(rng, mu, 4), mu, plan, target, max_factor=2.0)
    assert (4 + extra).max() <= 2 * 8


def test_a_pixels_extra_samples_do_not_depend_on_its_own_samples():
    """What makes the round unbiased: change one pixel's first-round samples as much as you like,
    its own extra count stays; its neighbours' (and the other colour's lambda) move."""
    rng = np.random.default_rng(4)
    mu, plan, target = scene(under=1.5)
    x = heavy(rng, mu, 4)
    base, _ = second_round(x, mu, plan, target)
    # every pixel, darkened to 0 and made a firefly: when the other colour's lambda took its
    # estimates over all eight neighbours, 86 of these 512 moved the pixel's own count
    for p in range(W * H):
        for f in (0.0, 40.0, 1e3):
            y = x.copy()
            y[p] *= f
            moved, _ = second_round(y, mu, plan, target)
            assert moved[p] == base[p], (p, f)
            if f == 40.0:
                assert moved.sum() != base.sum()


def _two_round_means(rule, seeds: int) -> tuple[np.ndarray, np.ndarray]:
    """(seeds, n) pixel means after both rounds; rule(x (n, 4), mu, plan, target) -> extra (n,)."""
    mu, plan, target = scene(under=2.0)
    out = []
    for s in range(seeds):
        rng = np.random.default_rng(2000 + s)
        x = heavy(rng, mu, 4)
        extra = rule(x, mu, plan, target)
        more = heavy(rng, mu, int(extra.max(initial=0)))
        mask = np.arange(more.shape[1])[None, :] < extra[:, None]
        out.append((x.sum(axis=1) + (more * mask).sum(axis=1)) / (4 + extra))
    return np.asarray(out), mu


def test_the_two_round_image_is_unbiased_and_the_z_test_catches_a_rule_that_is_not():
    def ours(x, mu, plan, target):
        return second_round(x, mu, plan, target)[0]

    def own_samples(x, mu, plan, target):  # sized from the pixel's own spread: biased
        s2 = x.var(axis=1, ddof=1)
        return np.minimum(np.floor(s2 / mu ** 2 * 8), 28).astype(np.int64)

    means, mu = _two_round_means(ours, 1500)
    assert abs(z_of(means, mu)) < 4.0
    biased, mu = _two_round_means(own_samples, 1500)
    assert abs(z_of(biased, mu)) > 6.0  # the same test has the power to see the bias it guards against


def resized(x: np.ndarray, plan, max_factor: float = 4.0) -> np.ndarray:
    """pixel_relative's second round (resize_pixels) after first-round samples x (n, k)."""
    return resize_pixels(sums_of(x), np.full(x.shape[0], x.shape[1], np.int64), plan, W, H, BudgetSettings(),
                         max_factor)


def test_a_pixel_relative_round_gives_each_pixel_what_its_target_asks():
    """The plan predicted half the variance (tau = its variance of the mean at N = 32): the true
    need is 64 samples a pixel, which the round reaches from the neighbours' spread after a
    first round of 16 (samples mu x lognormal(0, 0.5): a moderate tail; with lognormal(0, 1)'s the
    16 samples' variances are so skewed that (error / target)^2 came out 1.2-1.5, the noise of the
    neighbours' figure); a plan that over-predicted keeps the first round (the round never
    takes samples away)."""
    rng = np.random.default_rng(6)
    s2 = np.exp(0.25) - 1.0  # variance of lognormal(0, 0.5) / e^(1/8)
    mu, _, _ = scene()
    plan = make_plan(np.full(mu.size, 32), mu ** 2 * s2 / 32 / 2.0)

    def samples(k):
        return mu[:, None] * rng.lognormal(0.0, 0.5, (mu.size, k)) / np.exp(0.125)
    for _ in range(3):
        total = 16 + resized(samples(16), plan)
        assert total.dtype == np.int64 and 0.85 < total.mean() / 64 < 1.15
        assert 0.85 < np.mean(mu ** 2 * s2 / total / plan.tau) < 1.2  # mean (error / target)^2
    over = make_plan(np.full(mu.size, 32), mu ** 2 * s2 / 32 * 4.0)  # needs 8, has 16
    assert resized(samples(16), over).mean() < 1.0
    assert (16 + resized(samples(16), plan, max_factor=1.5)).max() <= 48


def test_a_pixel_relative_round_never_sizes_a_pixel_by_its_own_samples():
    rng = np.random.default_rng(7)
    mu, plan, _ = scene(under=1.5)
    x = heavy(rng, mu, 4)
    base = resized(x, plan)
    for p in range(W * H):
        for f in (0.0, 40.0):
            y = x.copy()
            y[p] *= f
            moved = resized(y, plan)
            assert moved[p] == base[p], (p, f)


def test_a_pixel_relative_round_survives_a_tolerance_whose_square_underflows():
    """tau at the plan's floor (the smallest float): the variances over it overflow, and their
    ratio inf / inf was a NaN that became -2^63 extra samples; such a pixel needs the cap."""
    import dataclasses
    mu, _, _ = scene()
    plan = dataclasses.replace(make_plan(np.full(mu.size, 1 << 20), np.full(mu.size, 1e4)),
                               tau=np.full(mu.size, np.finfo(float).tiny))
    extra = resized(heavy(np.random.default_rng(1), mu * 1e3, 16), plan)
    assert extra.dtype == np.int64 and np.all(extra == BudgetSettings().n_max - 16)


def test_the_pixel_relative_two_round_image_is_unbiased():
    means, mu = _two_round_means(lambda x, mu, plan, target: resized(x, plan), 1500)
    assert abs(z_of(means, mu)) < 4.0


def test_two_rounds_only_for_plans_big_enough_to_repay_them():
    from renderer.budget import Tolerance
    from renderer.job import JobSettings, final_samples, two_rounds
    from renderer.verify import VerifySettings

    job = JobSettings(tolerance=Tolerance(mode="image_relmse", value=1e-3))
    big, small = make_plan(np.full(64, 40), np.ones(64)), make_plan(np.full(64, 4), np.ones(64))
    assert two_rounds(big, job) and final_samples(big, job).sum() < 0.6 * big.N.sum()
    assert not two_rounds(small, job) and np.array_equal(final_samples(small, job), small.N)
    relative = JobSettings(tolerance=Tolerance(mode="pixel_relative", value=0.05))
    assert two_rounds(big, relative) and not two_rounds(small, relative)
    assert not two_rounds(big, JobSettings(tolerance=relative.tolerance, verify=VerifySettings(relative_rounds=False)))
    absolute = JobSettings(tolerance=Tolerance(mode="pixel_absolute", value=0.1))
    assert two_rounds(big, absolute) and not two_rounds(small, absolute)
    assert abs(final_samples(big, absolute).sum() / big.N.sum() - VerifySettings().absolute_share) < 0.05
    for other in (JobSettings(tolerance=absolute.tolerance, verify=VerifySettings(absolute_rounds=False)),
                  JobSettings(tolerance=job.tolerance, verify=VerifySettings(share=1.0)),
                  JobSettings(tolerance=job.tolerance, verify=VerifySettings(enabled=False))):
        assert not two_rounds(big, other) and np.array_equal(final_samples(big, other), big.N)


def test_the_predicted_error_map_is_at_the_samples_each_pixel_got():
    from renderer.job import predicted_stderr

    var, N, count = np.array([4.0, 1.0, 2.0]), np.array([4, 10, 3]), np.array([16, 10, 0])
    np.testing.assert_allclose(predicted_stderr(var, N, count), [1.0, 1.0, np.sqrt(2.0)])


@pytest.mark.parametrize("under", [0.25, 4.0])
def test_the_two_round_error_map_tracks_what_the_rounds_measured(under):
    """A plan that over- (under = 0.25) or under-predicted (4) the variance: after both rounds the
    error map's relMSE (renderer.job.predicted_error_map, two_rounds) over the true one is within
    15% of 1 on average over 8 seeds (each within [0.6, 1.6]: a heavy-tailed pixel's sample
    variance is that noisy), finite and positive, where the plan's variance over the samples got
    is off by the factor the plan was; a pixel with < 2 samples gets the neighbours' estimate."""
    from renderer.reallocate import measured_var_sample

    mu, plan, target = scene(under=under)
    ratios = []
    for seed in range(8):
        rng = np.random.default_rng(100 + seed)
        x1 = heavy(rng, mu, 4)
        extra, _ = second_round(x1, mu, plan, target, max_factor=64.0)
        k = 4 + extra
        x = [np.concatenate([x1[p], heavy(rng, mu[p:p + 1], int(extra[p]))[0]]) for p in range(mu.shape[0])]
        sums = sums_of(np.zeros((mu.shape[0], 1)))
        sums.count[:] = k
        sums.mean[:] = [xi.mean() for xi in x]
        sums.m2[:] = [((xi - xi.mean()) ** 2).sum() for xi in x]
        var = measured_var_sample(sums, plan, mu, W, H, EPS)
        assert np.all(np.isfinite(var)) and np.all(var > 0)
        truth = np.mean(mu ** 2 * SIGMA2 / k / (mu ** 2 + EPS))
        ratios.append(np.mean(var / k / (mu ** 2 + EPS)) / truth)
        assert 0.6 < ratios[-1] < 1.6
        planned = np.mean(plan.var_sample / k / (mu ** 2 + EPS)) / truth
        assert planned == pytest.approx(1.0 / under, rel=0.2)
    assert np.mean(ratios) == pytest.approx(1.0, abs=0.15)
    sums.count[0], sums.m2[0] = 1, 0.0  # no variance of its own: the neighbours' estimate alone
    assert measured_var_sample(sums, plan, mu, W, H, EPS)[0] > 0


def test_a_pixels_relmse_is_measured_across_its_halves():
    """At ~8 samples a pixel, its variance over its own mean reads low where one sample carries
    it (the two are correlated); measured across the halves (variance of one, value of the other
    and the pilot) it reads near the truth, capped at CROSS_CAP x the own figure where the other
    half missed the spike (its value ~0)."""
    from renderer.reallocate import CROSS_CAP, measured_relmse
    from renderer.verify import pixel_values

    eps = 1e-2
    mu = np.linspace(0.2, 2.0, 20000)
    spikes = {"lognormal": (lambda rng, k: heavy(rng, mu, k), SIGMA2),
              "spike 1 in 10": (lambda rng, k: mu[:, None] * (rng.random((mu.size, k)) < 0.1) / 0.1, 9.0)}
    for name, (draw, rel_var) in spikes.items():
        rng = np.random.default_rng(7)
        final, pilot = sums_of(draw(rng, 8)), sums_of(draw(rng, 2))
        value = pixel_values(pilot, final)
        own = np.mean(final.variance_rgb() / (value ** 2 + eps), axis=1)
        u = measured_relmse(final, pilot, value, eps)
        truth = float(np.mean(mu ** 2 * rel_var / (mu ** 2 + eps)))
        assert np.all(np.isfinite(u)) and np.all(u <= CROSS_CAP * own + 1e-12), name
        assert own.mean() / truth < 0.7, name  # the bias the halves remove
        assert 0.8 < u.mean() / truth < 1.3, (name, u.mean() / truth)
    few = sums_of(heavy(np.random.default_rng(8), mu, 4))  # halves of 2: the own figure
    v = pixel_values(SampleSums.zeros(mu.size), few)
    np.testing.assert_array_equal(measured_relmse(few, SampleSums.zeros(mu.size), v, eps),
                                  np.mean(few.variance_rgb() / (v ** 2 + eps), axis=1))


def _estimates_numpy(u, pred, ok, width, height, offsets):
    """reallocate.estimates as numpy passes (the expression its kernel replaces)."""
    from renderer.reallocate import neighbour_mean
    w, cnt = neighbour_mean(u, ok, width, height, offsets)
    b, _ = neighbour_mean(pred, ok, width, height, offsets)
    window = np.where(cnt > 0, w, pred)
    ratio = np.where((cnt > 0) & (b > 0), pred * w / np.where(b > 0, b, 1.0), pred)
    return np.sqrt(window * ratio)


@pytest.mark.parametrize("shape", [(16, 16), (7, 3), (1, 9), (5, 1), (1, 1)])
def test_the_estimates_kernel_gives_the_numpy_expressions_bytes(shape):
    from renderer.reallocate import NEIGHBOURS, SAME_COLOUR, estimates
    H_, W_ = shape
    rng = np.random.default_rng(8)
    n = W_ * H_
    u = rng.lognormal(0.0, 2.0, n) * (rng.random(n) < 0.9)
    pred = rng.lognormal(0.0, 1.0, n) * (rng.random(n) < 0.8)
    for ok in (rng.random(n) < 0.7, np.ones(n, bool), np.zeros(n, bool)):
        for offsets in (NEIGHBOURS, SAME_COLOUR):
            got = estimates(u, pred, ok, W_, H_, offsets)
            assert np.array_equal(got, _estimates_numpy(u, pred, ok, W_, H_, offsets)), (ok.mean(), offsets)


def test_the_second_round_is_the_same_on_one_thread_or_two(monkeypatch):
    """From MIN_PARALLEL_PIXELS the two colours' lambdas are solved on two threads: the counts
    and the figure are the bytes of solving them one after the other."""
    import renderer.reallocate as ra
    from renderer.workpool import MIN_PARALLEL_PIXELS

    side = int(np.ceil(np.sqrt(MIN_PARALLEL_PIXELS)))
    n = side * side
    rng = np.random.default_rng(4)
    mu = rng.uniform(0.2, 2.0, n)
    plan = make_plan(np.full(n, 8), mu ** 2 * SIGMA2 / 8)
    sums = sums_of(heavy(rng, mu, 4))
    args = (sums, SampleSums.zeros(n), np.full(n, 4, np.int64), plan, mu, np.repeat(mu[:, None], 3, axis=1),
            side, side, float(np.mean(plan.var_pixel / (mu ** 2 + EPS))) / 2, BudgetSettings(), 4.0)
    two = reallocate(*args)
    monkeypatch.setattr(ra, "threads_for", lambda pixels, threads: 1)
    one = reallocate(*args)
    assert np.array_equal(one[0], two[0]) and one[1] == two[1] and one[0].sum() > 0


def test_a_two_round_verdict_reports_the_relmse_the_round_measured():
    """A two-round image_relmse job's Verdict.ratio (summary.json's verify figure) is measured
    over predicted error as the second round measured it, across each pixel's halves
    (measured_relmse), not from its own samples' variance over their value, which reads low
    at a few samples a pixel (the one-round check reports it so too)."""
    from conftest import example_scene
    from renderer.budget import Tolerance
    from renderer.job import JobSettings, final_samples, final_tasks, two_rounds
    from renderer.local import render_to_tolerance
    from renderer.reallocate import measured_relmse
    from renderer.sparse_pilot import is_compact, sampled_pixels
    from renderer.tasks import merge_rendered
    from renderer.verify import measured_terms, pixel_values

    scene = example_scene("cornell", 32)
    job = JobSettings(tolerance=Tolerance(mode="image_relmse", value=1e-3))
    res = render_to_tolerance(scene, job, seed=2)
    plan = res.schedule.plan
    assert two_rounds(plan, job) and res.verdict.extra.sum() > 0
    first = final_samples(plan, job)
    # the first round's sums: the final stage's samples 0 .. first - 1 of every pixel
    first_sums, _ = merge_rendered(scene, final_tasks(plan, 32, 32, job), 2, 32 * 32)
    held = sampled_pixels(32, 32) if is_compact(res.pilot, 32 * 32) else None
    value = pixel_values(res.pilot, first_sums, held)
    weight = 1.0 / (res.schedule.I ** 2 + job.budget.relmse_eps)
    ok = (first_sums.count >= 2) & (plan.var_sample > 0)
    pred = (weight * plan.var_pixel * plan.N / np.maximum(first, 1))[ok].sum()
    cross = measured_relmse(first_sums, res.pilot, value, job.budget.relmse_eps, held) / np.maximum(first_sums.count, 1)
    own = measured_terms(first_sums, weight, job.budget.relmse_eps, value)
    assert res.verdict.ratio == pytest.approx(cross[ok].sum() / pred, rel=1e-12)
    assert abs(own[ok].sum() / pred - res.verdict.ratio) > 1e-3 * res.verdict.ratio  # a different figure
