"""The numerically hard cases of /work/shared/hard-cases.md, at the level of the mathematics.

Cases 2, 15, 16, 17 and 18 need the real tracer; what can be shown on the synthetic ray tree is
here (2: caps and finiteness under a rare bright light; 15: the i.i.d. case is exact, see
test_variance.py), the rest is listed in the module's report.
"""
import numpy as np
import pytest
from pydantic import ValidationError

from renderer.accum import PilotSums, SampleSums
from renderer.budget import MIN_TOLERANCE, BudgetSettings, Tolerance, plan
from renderer.pilot import PilotSettings, level_stats
from renderer.rates import RateSettings, optimal_rates
from renderer.variance import cost, variance
from synthetic_tree import Scene, pilot_sums, simulate, var_with_se
from test_budget import assert_finite, level_stats_of
from test_pilot import achieved_over_tau, block_image
from test_rates import grid_minimum, objective, rr_invalid_pixel

M = (4, 4, 3)


def zero_pixels(ss, ps, rows):
    for acc, names in ((ss, ("sum_rgb", "mean", "m2")), (ps, ("s2_sum", "h_sum", "n_int"))):
        for name in names:
            getattr(acc, name)[rows] = 0
    ps.rays[rows, 1:] = 0


def test_case01_all_zero_pilot():
    W = 6
    ss, ps = pilot_sums([Scene()], np.zeros(W * W, int), 8, M, np.random.default_rng(1))
    zero_pixels(ss, ps, [14])  # one pixel whose pilot found nothing
    st = level_stats(ss, ps, M, W, W, np.arange(W * W))
    assert st.all_zero[14] and st.V0[14] > 0  # rule of three: zero is not evidence of zero
    pl = plan(st, Tolerance(mode="pixel_absolute", value=0.1))
    assert_finite(pl)
    assert pl.N[14] >= 1
    # the final estimate at those rates is unbiased for the pixel's true value
    sc = Scene()
    y = simulate(sc, pl.rates[14], 40_000, np.random.default_rng(2)).Y0
    var = variance(sc.V0, sc.Vs[None], sc.Hs[None], sc.p[None], pl.rates[14:15])[0]
    assert abs(y.mean() - sc.I) < 4 * np.sqrt(var / y.size)
    # an image whose pilot is all zero: rates 1, N = N_min, nothing divides by zero
    zero_pixels(ss, ps, slice(None))
    st0 = level_stats(ss, ps, M, W, W, np.arange(W * W))
    pl0 = plan(st0, Tolerance(mode="pixel_relative", value=0.01), budget=BudgetSettings(n_min=4))
    assert_finite(pl0)
    assert np.all(pl0.N == 4) and np.all(pl0.rates == 1.0)


def sky_sums(n, value=0.7, P=16):
    ss, ps = SampleSums.zeros(n), PilotSums.zeros(n, 3)
    ss.count[:], ss.mean[:], ss.sum_rgb[:] = P, value, value * P
    ps.rays[:, 0], ps.n_par[:, 1] = P, P
    return ss, ps


def test_case03_zero_variance_pixels():
    W = 5
    ss, ps = sky_sums(W * W)
    st = level_stats(ss, ps, M, W, W, np.arange(W * W))
    pl = plan(st, Tolerance(mode="pixel_relative", value=1e-3), budget=BudgetSettings(n_min=2))
    assert_finite(pl)
    assert np.all(pl.N == 2) and np.all(pl.var_sample == 0)
    assert np.allclose(st.I, 0.7, rtol=1e-15)  # the value is exact to rounding


def test_case04_smooth_interior_fixed_n_lower_rates():
    st = level_stats_of([Scene(smooth=True)], [0])
    r_eff = optimal_rates(st)
    v_eff = variance(st.V0, st.Vs, st.Hs, st.p, r_eff)[0]
    tau = 5.0 * v_eff  # Var/tau < 1 at the efficient rates
    pl = plan(st, Tolerance(mode="pixel_absolute", value=np.sqrt(tau)))
    assert_finite(pl)
    assert pl.N[0] == 1 and pl.n_reoptimised == 1
    assert pl.var_sample[0] <= tau * (1 + 1e-12)
    assert pl.cost_sample[0] < 0.5 * cost(st.t, st.p, r_eff)[0]
    assert pl.rates.max() <= RateSettings().r_max and pl.cost_sample[0] <= RateSettings().max_rays
    # the achieved variance of a render at those rates is what was predicted (N = 1 per render)
    sc = Scene(smooth=True)
    y = simulate(sc, pl.rates[0], 30_000, np.random.default_rng(4)).Y0
    emp, se = var_with_se(y)
    assert abs(emp - pl.var_sample[0]) < 4.5 * se and emp < tau


def test_case05_deep_levels_few_pilot_rays():
    scenes, pix_scene = block_image(16)
    ss, ps = pilot_sums(scenes, pix_scene, 4, M, np.random.default_rng(5))
    st = level_stats(ss, ps, M, 16, 16, np.arange(pix_scene.size))
    for name in ("V0", "Vs", "Hs"):
        assert np.all(np.isfinite(getattr(st, name))) and np.all(getattr(st, name) >= 0)
    r = optimal_rates(st)
    ex = lambda a: np.array([getattr(scenes[k], a) for k in pix_scene])  # noqa: E731
    pred = variance(st.V0, st.Vs, st.Hs, st.p, r)
    true = variance(ex("V0"), ex("Vs"), ex("Hs"), ex("p"), r)
    assert 0.5 < pred.sum() / true.sum() < 2.0


@pytest.mark.parametrize("P, mean_hi, over_hi", [(8, 1.4, 0.15), (32, 1.2, 0.06)])
def test_case06_noisy_pilot_calibration(P, mean_hi, over_hi):
    """Achieved true Var/N over tau across pixels and seeds (measured at the defaults:
    8 samples 1.06 / 10.2% above 2 tau, 32 samples 0.95 / 2.6%)."""
    scenes, pix_scene = block_image()
    e = np.concatenate([achieved_over_tau(scenes, pix_scene, 24, P, PilotSettings(), s)
                        for s in (200, 201)])
    assert 0.6 < e.mean() < mean_hi
    assert (e > 2).mean() < over_hi


def test_case07_extreme_tolerance():
    st = level_stats_of([Scene()], [0, 0])
    tiny = plan(st, Tolerance(mode="pixel_absolute", value=MIN_TOLERANCE))  # below it refused: tau underflowed
    assert_finite(tiny)
    assert np.all(tiny.N == BudgetSettings().n_max) and tiny.n_at_max == 2
    huge = plan(st, Tolerance(mode="pixel_absolute", value=1e6))
    assert np.all(huge.N == 1)
    big = plan(st, Tolerance(mode="pixel_absolute", value=1e-7), budget=BudgetSettings(n_max=2**40))
    assert big.N.dtype == np.int64 and np.all(big.N > 2**31)  # no int32 overflow
    black = level_stats_of([Scene()], [0])
    object.__setattr__(black, "I", np.zeros(1))
    rel = plan(black, Tolerance(mode="pixel_relative", value=0.1))
    assert rel.tau[0] == pytest.approx((0.1 * BudgetSettings().relative_floor) ** 2)
    for bad in (0.0, -0.1, float("nan")):
        with pytest.raises(ValidationError):
            Tolerance(mode="pixel_relative", value=bad)


def test_case08_clamped_rates_predict_correctly():
    sc = Scene()
    st = level_stats_of([sc], [0])
    r = np.array([[20.0, 0.05, 1.0]])  # both clamps
    pred = variance(st.V0, st.Vs, st.Hs, st.p, r)[0]
    y = simulate(sc, r[0], 20_000, np.random.default_rng(8)).Y0
    emp, se = var_with_se(y)
    assert abs(emp - pred) < 4.5 * se
    s = RateSettings(r_min=0.5, r_max=5.0, max_rays=10.0)
    rr = optimal_rates(level_stats_of([Scene(smooth=True), sc], [0, 1]), s)
    assert rr.min() >= 0.5 and rr.max() <= 5.0


def test_case09_rr_invalid_returns_one_and_matches_grid():
    st, s = rr_invalid_pixel(), RateSettings(max_rays=1e9)
    r = optimal_rates(st, s)
    assert r[0, 1] == 1.0 and np.all(np.isfinite(r))
    assert objective(st, r)[0] == pytest.approx(grid_minimum(st, s)[1], rel=1e-4)


def test_case10_rr_zeroes_only_the_spawned_ray():
    """Walls that emit and reflect: the path has collected emission before RR at level 2. The
    extra RR term must use H (spawned ray) not E[g^2] (whole sample)."""
    sc = Scene()
    sc.e[1] = sc.e[1] + 0.4 * sc.s[2]  # emission on surfaces that go on reflecting
    sc._exact()
    r = np.array([[1.0, 0.3, 0.5]])
    st = level_stats_of([sc], [0])
    right = variance(st.V0, st.Vs, st.Hs, st.p, r)[0]
    wrong = variance(st.V0, st.Vs, sc.Gs[None], st.p, r)[0]
    emp, se = var_with_se(simulate(sc, r[0], 50_000, np.random.default_rng(10)).Y0)
    assert abs(emp - right) < 4.5 * se
    assert abs(emp - wrong) > 10 * se


def test_case11_fractional_splitting_term():
    sc = Scene()
    st = level_stats_of([sc], [0])
    r = np.array([[1.5, 1.5, 1.5]])
    exact = variance(st.V0, st.Vs, st.Hs, st.p, r)[0]
    no_kappa = variance(st.V0, st.Vs, 0 * st.Hs, st.p, r)[0]
    assert exact / no_kappa - 1 > 0.04  # ignoring the rounding term under-predicts ~5%
    emp, se = var_with_se(simulate(sc, r[0], 50_000, np.random.default_rng(11)).Y0)
    assert abs(emp - exact) < 4.5 * se
    assert abs(emp - exact) < abs(emp - no_kappa)


def merged(chunks):
    total = SampleSums.zeros(1)
    for x in chunks:
        part = SampleSums.zeros(1)  # an empty part stays all zeros, as a task would return it
        if x.size:
            part.count[0], part.mean[0] = x.size, x.mean()
            part.m2[0] = ((x - x.mean()) ** 2).sum()
            part.sum_rgb[0] = x.sum()
        total.merge_into(np.array([0]), part)
    return total


def test_case12_float64_accumulation_of_a_long_constant_render():
    chunks = [np.full(10_000, 1000.0)] * 1000  # 10^7 samples
    total = merged(chunks)
    assert total.count[0] == 10**7
    assert total.image()[0, 0] == pytest.approx(1000.0, rel=1e-9)
    assert total.mean[0] == pytest.approx(1000.0, rel=1e-9) and total.variance()[0] < 1e-12


def test_case13_chan_merge_of_offset_plus_noise():
    rng = np.random.default_rng(13)
    x = 1000.0 + 0.01 * rng.standard_normal(1_000_000)
    cuts = np.sort(rng.choice(x.size, 200, replace=False))
    total = merged([c for c in np.split(x, cuts) if c.size] + [np.empty(0)])
    assert total.variance()[0] == pytest.approx(np.var(x, ddof=1), rel=1e-6)
    assert total.mean[0] == pytest.approx(x.mean(), rel=1e-12)
    x32 = x.astype(np.float32)
    naive = float(np.mean(x32 * x32) - np.mean(x32) ** 2)
    assert abs(naive - 1e-4) > 1e-3  # why the naive formula is not used


def test_case14_pilot_and_final_merged_by_count_is_unbiased():
    """Pilot at rates m and final render at other rates, merged with count weights (not
    inverse-variance weights from the same samples): unbiased over many seeds."""
    sc = Scene()
    rng = np.random.default_rng(14)
    reps, P, N = 2000, 8, 24
    pilot = simulate(sc, M, reps * P, rng).Y0.reshape(reps, P)
    final = simulate(sc, (2.0, 0.4, 0.7), reps * N, rng).Y0.reshape(reps, N)
    combined = (pilot.sum(axis=1) + final.sum(axis=1)) / (P + N)
    assert abs(combined.mean() - sc.I) < 4 * combined.std(ddof=1) / np.sqrt(reps)


def test_case02_rare_bright_light_stays_within_caps():
    """Needs the tracer for the real thing; here: a light 40x brighter, 4-sample pilots, each
    pixel on its own (no pooling help): caps hold and nothing is non-finite."""
    sc = Scene(seed=11, bright=200.0)
    n = 256
    ss, ps = pilot_sums([sc], np.zeros(n, int), 4, M, np.random.default_rng(2))
    st = level_stats(ss, ps, M, n, 1, np.arange(n))
    s, b = RateSettings(), BudgetSettings(n_max=10**5)
    pl = plan(st, Tolerance(mode="pixel_relative", value=0.01), s, b)
    assert_finite(pl)
    assert pl.rates.max() <= s.r_max and pl.rates.min() >= s.r_min
    assert pl.cost_sample.max() <= s.max_rays * (1 + 1e-9) and pl.N.max() <= b.n_max
