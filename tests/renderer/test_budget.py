"""Tolerance -> N per pixel and the Plan (renderer.budget)."""
import numpy as np
import pytest
from pydantic import ValidationError

from renderer.budget import BudgetSettings, Tolerance, allocate_relmse, plan
from renderer.pilot import LevelStats
from renderer.rates import optimal_rates
from renderer.variance import cost, variance
from synthetic_tree import Scene, simulate, var_with_se


def level_stats_of(scenes, pix_scene, t=(1.0, 1.0, 1.0, 1.0)):
    """Exact moments as a LevelStats (what a perfect pilot would give)."""
    ex = lambda a: np.array([getattr(scenes[k], a) for k in pix_scene], float)  # noqa: E731
    n = len(pix_scene)
    return LevelStats(V0=ex("V0"), Vs=ex("Vs"), Hs=ex("Hs"), p=ex("p"), t=np.tile(t, (n, 1)),
                      I=ex("I"), n_pilot=np.full(n, 10**6), all_zero=np.zeros(n, bool),
                      intersections=np.full((n, 3), 10**6))


SCENES = [Scene(), Scene(seed=3), Scene(seed=11, bright=40), Scene(smooth=True)]
STATS = level_stats_of(SCENES, [0, 1, 2, 3, 0, 1])


def assert_finite(pl):
    for name in ("rates", "N", "tau", "var_sample", "var_pixel", "cost_sample"):
        assert np.all(np.isfinite(getattr(pl, name))), name
    assert np.isfinite(pl.total_rays) and np.isfinite(pl.predicted_error)
    assert pl.N.dtype == np.int64


@pytest.mark.parametrize("value, message", [
    (0.0, "must be > 0"), (-1.0, "must be > 0"), (float("nan"), "finite"), (float("inf"), "finite"),
    (1e160, "at most 1e\\+30")])  # audit: 1e160 overflowed (t scale)^2 in the pilot's sizing
def test_tolerance_refuses_bad_values(value, message):
    with pytest.raises(ValidationError, match=message):
        Tolerance(mode="pixel_absolute", value=value)


def test_tolerance_refuses_unknown_mode():
    with pytest.raises(ValidationError, match="pixel_absolute"):
        Tolerance(mode="psnr", value=30)


def test_pixel_absolute():
    pl = plan(STATS, Tolerance(mode="pixel_absolute", value=0.05))
    assert_finite(pl)
    np.testing.assert_array_equal(pl.N, np.ceil(pl.var_sample / 0.05 ** 2))
    assert np.all(pl.var_pixel <= 0.05 ** 2 * (1 + 1e-12))
    assert pl.predicted_error <= 0.05 * (1 + 1e-12)
    assert pl.total_rays == pytest.approx(np.sum(pl.N * pl.cost_sample))


def test_pixel_relative_uses_floor():
    budget = BudgetSettings(relative_floor=0.5)
    pl = plan(STATS, Tolerance(mode="pixel_relative", value=0.02), budget=budget)
    assert_finite(pl)
    np.testing.assert_allclose(pl.tau, (0.02 * np.maximum(STATS.I, 0.5)) ** 2)
    assert pl.predicted_error <= 0.02 * (1 + 1e-12)


def test_image_relmse_meets_target_at_lower_cost_than_uniform():
    tol = Tolerance(mode="image_relmse", value=1e-3)
    pl = plan(STATS, tol)
    assert_finite(pl)
    assert pl.predicted_error <= 1e-3 * (1 + 1e-12)
    w = pl.var_sample / (STATS.I ** 2 + 1e-2)
    # the same error with one N for all pixels costs more
    n_uniform = np.mean(w) / 1e-3
    assert np.sum(pl.N * pl.cost_sample) < n_uniform * np.sum(pl.cost_sample)
    # Lagrange: N proportional to sqrt(w / C) (up to the ceil)
    ratio = pl.N / np.sqrt(w / pl.cost_sample)
    assert ratio.max() / ratio.min() < 1.01


def test_relmse_allocation_water_fills_at_n_max():
    w, c = np.r_[np.ones(10), 100.0], np.ones(11)
    N = allocate_relmse(w, c, target=1.0, n_max=15)  # unclamped the last pixel would take 18.2
    assert N[-1] == 15 and np.all(N[:-1] < 15)
    assert np.mean(w / N) == pytest.approx(1.0)
    # an impossible target leaves every pixel at n_max
    assert np.all(allocate_relmse(w, c, target=1e-9, n_max=15) == 15)


def test_image_relmse_reports_the_pixels_capped_at_n_max():
    # audit: allocate_relmse caps N, so var / tau was n_max exactly and no clamp was ever reported
    pl = plan(STATS, Tolerance(mode="image_relmse", value=1e-12), budget=BudgetSettings(n_max=1000))
    assert_finite(pl)
    assert np.all(pl.N == 1000) and pl.n_at_max == STATS.V0.size
    assert pl.predicted_error > 1e-12


def test_the_least_tolerance_plans_n_max_without_warnings_and_one_whose_square_underflows_is_refused():
    import warnings

    from renderer.budget import MIN_TOLERANCE

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # audit: "overflow encountered in divide" reached the worker logs
        pl = plan(STATS, Tolerance(mode="pixel_absolute", value=MIN_TOLERANCE), budget=BudgetSettings(n_max=1000))
    assert np.all(pl.N == 1000) and pl.n_at_max == STATS.V0.size
    with pytest.raises(ValueError, match="at least 1e-30"):  # planned on a tau floored at the least float
        Tolerance(mode="pixel_absolute", value=1e-300)


def test_n_clamps_are_reported():
    pl = plan(STATS, Tolerance(mode="pixel_absolute", value=1e-6), budget=BudgetSettings(n_max=1000))
    assert_finite(pl)
    assert np.all(pl.N == 1000) and pl.n_at_max == STATS.V0.size
    assert pl.predicted_error > 1e-6


@pytest.mark.parametrize("need", [1.2, 1.5, 2.7])
def test_rounded_up_n_lowers_the_rates_to_the_target(need):
    """N = ceil(Var/tau) leaves slack (at Var/tau = 1.2, N = 2 delivers 0.6 of the target): the
    rates are re-optimised at that N to Var = N tau, for less cost, and renders at them (N
    samples each, several seeds) achieve the target, not Var / (N tau) of it."""
    sc = Scene()
    st = level_stats_of([sc], [0])
    r_eff = optimal_rates(st)
    v_eff = variance(st.V0, st.Vs, st.Hs, st.p, r_eff)[0]
    tau = v_eff / need
    pl = plan(st, Tolerance(mode="pixel_absolute", value=np.sqrt(tau)))
    assert_finite(pl)
    N = int(np.ceil(need))
    assert pl.N[0] == N and pl.n_reoptimised == 1
    assert pl.var_sample[0] == pytest.approx(N * tau, rel=1e-3) and pl.var_sample[0] <= N * tau
    assert pl.cost_sample[0] < cost(st.t, st.p, r_eff)[0]
    # single camera samples at the plan's rates: their variance is N tau, so N of them give tau
    z, ratios = [], []
    for seed in (21, 22, 23):
        y = simulate(sc, pl.rates[0], 40_000, np.random.default_rng(seed)).Y0
        emp, se = var_with_se(y)
        z.append((emp - N * tau) / se)
        ratios.append(emp / (N * tau))
    assert max(abs(v) for v in z) < 4.5, z
    # before the re-optimisation the same renders delivered need / N of the target (0.6-0.9)
    assert 0.95 < np.mean(ratios) < 1.05, ratios


def test_a_plan_a_second_round_resizes_keeps_its_efficient_rates():
    """resized (renderer.job.second_round_for: image_relmse in two rounds): where it says a
    second round sizes N again the ceil() slack is left to that round, so the rates stay the
    Var x C optimum and only hard case 4's N = n_min pixels are re-optimised; where it does not
    the rates are tightened as ever."""
    sc = Scene()
    st = level_stats_of([sc], [0])
    r_eff = optimal_rates(st)
    tau = variance(st.V0, st.Vs, st.Hs, st.p, r_eff)[0] / 2.7  # N = 3, slack 0.9 of the target
    tol = Tolerance(mode="pixel_absolute", value=np.sqrt(tau))
    kept = plan(st, tol, resized=lambda N: N.mean() >= 3.0)
    assert_finite(kept)
    assert kept.N[0] == 3 and kept.n_reoptimised == 0
    np.testing.assert_array_equal(kept.rates, r_eff)
    tightened = plan(st, tol, resized=lambda N: N.mean() >= 4.0)  # mean N 3 is below it: N is final
    assert tightened.n_reoptimised == 1 and tightened.cost_sample[0] < kept.cost_sample[0]
    low = plan(st, Tolerance(mode="pixel_absolute", value=1e3), resized=lambda N: N.mean() >= 1.0)  # N = n_min = 1
    assert low.N[0] == 1 and low.n_reoptimised == 1 and low.cost_sample[0] < kept.cost_sample[0]


def test_the_strata_slack_is_spent_on_cheaper_rates(monkeypatch):
    """Hard case 4 with stratified split children: the search at N = n_min meets the target for
    independent children, and the strata's credit leaves the pixel under it; strata_give_back
    searches again with that credit and lands closer to the target, never above it, for less
    cost (budget.STRATA_ROUNDS = 0: without it)."""
    import dataclasses
    from renderer import budget
    from renderer.strata import K_MODEL

    st = level_stats_of([Scene()], [0])
    V1 = st.Vs[:, 0]
    st = dataclasses.replace(st, B=V1[:, None] * 0.5 * (1.0 - 1.0 / np.arange(2, K_MODEL + 1))[None, :])
    r_eff = optimal_rates(st)
    tau = 1.2 * variance(st.V0, st.Vs, st.Hs, st.p, r_eff, st.B)[0]  # Var/tau < 1: N = n_min
    tol = Tolerance(mode="pixel_absolute", value=np.sqrt(tau))
    spent = plan(st, tol)
    monkeypatch.setattr(budget, "STRATA_ROUNDS", 0)
    kept = plan(st, tol)
    for pl in (spent, kept):
        assert_finite(pl)
        assert pl.N[0] == 1 and pl.var_pixel[0] <= tau * (1 + 1e-12)
    assert kept.var_pixel[0] < spent.var_pixel[0] <= tau
    assert kept.var_pixel[0] < 0.85 * tau < 0.99 * tau < spent.var_pixel[0]  # measured 0.80 / 0.997
    assert spent.cost_sample[0] < kept.cost_sample[0]


def test_a_search_that_breaks_the_stratified_target_keeps_the_start_rates():
    """The searches at fixed N (tightened_rates for the ceil() slack) meet N tau for independent
    children. Where the pilot's B came out negative (the strata predicted to add variance, as an
    unbiased estimate may), the stratified variance at the rates they found is above N tau: the
    pixel keeps its start rates, for which N was sized, instead of taking more samples (it took
    N = 5 and 7 where ceil() gave 3 and 4, at lower rates); with a positive B the tightened
    rates stand."""
    import dataclasses
    from renderer.strata import K_MODEL

    st = level_stats_of([Scene()], [0])
    V1 = st.Vs[:, 0]
    for sign in (-0.9, 0.5):
        s2 = dataclasses.replace(st, B=V1[:, None] * sign / np.arange(1, K_MODEL)[None, :])
        start = optimal_rates(s2)
        v = variance(s2.V0, s2.Vs, s2.Hs, s2.p, start, s2.B)[0]
        for d in (2.3, 2.7, 3.5):
            tau = v / d
            pl = plan(s2, Tolerance(mode="pixel_absolute", value=float(np.sqrt(tau))))
            assert_finite(pl)
            assert pl.N[0] == int(np.ceil(d)) and pl.var_pixel[0] <= tau * (1 + 1e-12)
            if sign < 0:
                np.testing.assert_array_equal(pl.rates, start)
                assert pl.n_reoptimised == 0  # its rates were not lowered in the end
            else:
                assert pl.cost_sample[0] < cost(s2.t, s2.p, start)[0] and pl.n_reoptimised == 1


def test_image_relmse_gives_the_strata_slack_back_only_at_n_min(monkeypatch):
    """image_relmse spends the strata's credit (strata_give_back) at hard case 4's N = n_min
    alone: a pixel above it keeps the rates its ceil() slack was tightened to, as with the
    give-back off; the same pixel under pixel_absolute (at the same N and target) still gets it.
    One pixel, so image_relmse's tau is its own Var / N."""
    import dataclasses
    from renderer import budget
    from renderer.strata import K_MODEL

    st = level_stats_of([Scene()], [0])
    V1 = st.Vs[:, 0]
    st = dataclasses.replace(st, B=V1[:, None] * 0.5 * (1.0 - 1.0 / np.arange(2, K_MODEL + 1))[None, :])
    w = 1.0 / (st.I[0] ** 2 + BudgetSettings().relmse_eps)
    v = variance(st.V0, st.Vs, st.Hs, st.p, optimal_rates(st), st.B)[0]
    relmse = Tolerance(mode="image_relmse", value=w * v / 2.7)  # N = 3, a ceil() slack
    spent = plan(st, relmse)
    tau = float(spent.tau[0])
    absolute = Tolerance(mode="pixel_absolute", value=float(np.sqrt(tau)))
    spent_abs = plan(st, absolute)
    monkeypatch.setattr(budget, "STRATA_ROUNDS", 0)
    kept, kept_abs = plan(st, relmse), plan(st, absolute)
    for pl in (spent, kept, spent_abs, kept_abs):
        assert_finite(pl)
        assert pl.N[0] == 3 and pl.var_pixel[0] <= tau * (1 + 1e-12)
    np.testing.assert_array_equal(spent.rates, kept.rates)
    assert spent.var_pixel[0] == kept.var_pixel[0]
    assert spent_abs.cost_sample[0] < kept_abs.cost_sample[0]  # the pixel modes spend it


def test_image_relmse_counts_what_pixels_without_variance_spend():
    """Pixels whose variance is 0 at their Var*C rates (a stratified split removes all of it: the
    room at max_depth 2 of a numerics sweep, whose statistics these are) but not at cheaper ones
    have relMSE weight 0. Their cheaper rates are priced before the allocation, so the plan's
    predicted relMSE stays within the tolerance (it was 0.571 at 0.5 when they spent their share
    after it) and they still take the cheaper rates rather than the full split."""
    from renderer.strata import K_MODEL

    n_zero, n_lit = 45, 211
    rows = [(0.0, 0.0019, 0.0175, 0.834, 0.0022, 0.07)] * n_zero + [(1.17, 0.12, 0.339, 0.978, 0.0, 0.034)] * n_lit
    V0, V1, H1, p1, B1, I = (np.array(c) for c in zip(*rows))
    n = V0.size
    st = LevelStats(V0=V0, Vs=V1[:, None], Hs=H1[:, None], p=p1[:, None], t=np.tile([1.0, 1.017], (n, 1)),
                    I=I, n_pilot=np.full(n, 10**6), all_zero=np.zeros(n, bool),
                    intersections=np.full((n, 1), 10**6), B=np.repeat(B1[:, None], K_MODEL - 1, axis=1))
    r_eff = optimal_rates(st)
    assert np.all(variance(st.V0, st.Vs, st.Hs, st.p, r_eff, st.B)[:n_zero] == 0)
    for t in (0.5, 0.05):
        pl = plan(st, Tolerance(mode="image_relmse", value=t))
        assert_finite(pl)
        assert pl.predicted_error <= t * (1 + 1e-9), (t, pl.predicted_error)
        assert np.all(pl.cost_sample[:n_zero] < cost(st.t, st.p, r_eff)[:n_zero])


def test_dof_kernels_are_numpys_bytes():
    """pilot._effective_dof and jensen_factor run one kernel pass each (renderer.dof_kernels):
    the numpy expressions' bytes, zeros (of both signs), NaN and inf included."""
    from types import SimpleNamespace

    from renderer.budget import jensen_factor
    from renderer.pilot import _effective_dof

    rng = np.random.default_rng(8)
    x = np.concatenate([rng.standard_normal(300) * 10.0 ** rng.integers(-5, 300, 300),
                        [0.0, -0.0, np.nan, np.inf, -np.inf, 2.0, 4.0, 4.000000001, 1e308]])
    with np.errstate(all="ignore"):
        own = np.maximum(x, 0.0)
        dof = np.where(own > 0, (own + 2.0) ** 2 / np.where(own > 0, own, 1.0), np.inf)
        jf = np.where(np.isinf(x), 1.0, np.where(x > 4.0, x / (x - 2.0), 2.0))
    assert _effective_dof(x, 2.0).tobytes() == dof.tobytes()
    assert jensen_factor(SimpleNamespace(dof=x, V0=x)).tobytes() == jf.tobytes()
