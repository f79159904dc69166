"""bench/efficiency_model.py's scoring of plans under known statistics (no rendering)."""
import numpy as np

from bench.efficiency_model import Scorer
from renderer.budget import Tolerance, plan
from renderer.pilot import LevelStats
from renderer.variance import cost, variance

# four kinds of pixel, 2 levels: (V_0, V_1*, V_2*, H*_0, H*_1, p_1, p_2, I), squared radiance units:
# a smooth interior (deep variance only), an edge (camera-level variance), a bright and noisy one,
# and a dark one
KINDS = np.array([[1e-4, 0.05, 0.02, 0.30, 0.10, 1.0, 0.8, 0.5],
                  [0.20, 0.02, 0.01, 0.20, 0.05, 1.0, 0.7, 0.4],
                  [0.50, 0.80, 0.30, 2.00, 0.50, 1.0, 0.9, 1.5],
                  [1e-3, 0.002, 0.001, 0.01, 0.005, 0.6, 0.5, 0.05]])


def exact_stats(kinds) -> LevelStats:
    """What a perfect pilot would give for pixels of these kinds (t = 1 ray per level)."""
    k = KINDS[list(kinds)]
    n = k.shape[0]
    return LevelStats(V0=k[:, 0], Vs=k[:, 1:3], Hs=k[:, 3:5], p=k[:, 5:7], t=np.ones((n, 3)), I=k[:, 7],
                      n_pilot=np.full(n, 10**6), all_zero=np.zeros(n, bool),
                      intersections=np.full((n, 2), 10**6), dof=np.full(n, np.inf))


def test_identical_pixels_gain_nothing_from_spreading_samples():
    score = Scorer(exact_stats([1] * 8), eps=1e-2)
    assert abs(score.allocation_only() / score.uniform() - 1.0) < 1e-9


def test_allocation_gain_is_the_cauchy_schwarz_ratio():
    T = exact_stats([0, 1, 2, 3, 0, 1, 2, 3])
    score = Scorer(T, eps=1e-2)
    ones = np.ones((8, 2))
    w = variance(T.V0, T.Vs, T.Hs, T.p, ones) / (T.I ** 2 + 1e-2)
    c = cost(T.t, T.p, ones)
    expected = np.mean(w) * np.mean(c) / np.mean(np.sqrt(w * c)) ** 2
    assert expected > 1.05  # the four trees really differ
    assert abs(score.allocation_only() / score.uniform() - expected) < 1e-9


def test_the_plan_from_exact_statistics_beats_allocation_alone():
    """Rates minimise each pixel's Var x cost, so at a tight tolerance (N large, rounding
    negligible) the plan is at least as efficient as spreading N at rates 1."""
    T = exact_stats([0, 1, 2, 3] * 4)
    score = Scorer(T, eps=1e-2)
    best = plan(T, Tolerance(mode="image_relmse", value=1e-5))
    assert score.efficiency(best.rates, best.N) >= 0.98 * score.allocation_only()
    rel, rays = score(best.rates, best.N)
    assert np.isfinite(rel) and np.isfinite(rays) and rays > 0


def test_continuous_n_at_the_plans_rates_is_never_below_the_planner():
    """The planner's N is integer, floored at n_min and clamped; N_p proportional to
    sqrt(w_p / c_p) at the same rates is the best N for them (Cauchy-Schwarz), so at a loose
    tolerance, where rounding and n_min bite, the continuous figure is at least the planner's."""
    T = exact_stats([0, 1, 2, 3] * 4)
    score = Scorer(T, eps=1e-2)
    for tol in (1e-5, 5e-2):
        best = plan(T, Tolerance(mode="image_relmse", value=tol))
        assert score.continuous(best.rates) >= score.efficiency(best.rates, best.N) * (1 - 1e-9)
    ones = np.ones((16, 2))
    assert score.continuous(ones) == score.allocation_only()


def test_model_gains_of_a_rendered_pilot_are_finite_and_the_bound_is_the_largest():
    # Cauchy-Schwarz: N_p proportional to sqrt(w_p / c_p) is never worse than the same N everywhere
    from bench.efficiency_model import model_gains
    from bench.report import scenes

    sc = scenes.load("cornell", size=(16, 16))
    c = model_gains(sc.compiled, 16, 16, sc.trace, 1e-3, truth_spp=8)
    assert c["truth_spp"] == 8 and c["levels"] >= 1
    assert np.isfinite(c["planner_gain"]) and c["planner_gain"] > 0
    assert c["allocation_only_gain"] >= 1.0 - 1e-3
    assert c["continuous_gain"] >= c["planner_gain"] - 1e-3
    # the rates minimising Var x C per pixel bound every choice of rates under real-valued N
    assert c["optimal_rates_gain"] >= max(c["continuous_gain"], c["allocation_only_gain"]) - 1e-3
    assert c["bound_gain"] == max(c["planner_gain"], c["continuous_gain"], c["allocation_only_gain"],
                                  c["optimal_rates_gain"])


def test_held_out_figures_and_swaps_of_rendered_pilots_are_finite_and_a_swap_of_nothing_changes_nothing():
    """model_study's held-out figures (T's plan and optimal rates scored under an independent
    big pilot: another seed, so other statistics) and statistic_swaps (a small pilot's plan
    scored under it, alone and with one statistic from T) are finite and positive."""
    from bench.efficiency_model import SWAPPED, model_study, statistic_swaps
    from bench.report import scenes

    sc = scenes.load("cornell", size=(16, 16))
    gains, best, score, held = model_study(sc.compiled, 16, 16, sc.trace, 1e-3, truth_spp=8)
    assert not np.array_equal(held.T.V0, score.T.V0)
    for k in ("held_out_planner_gain", "held_out_optimal_gain"):
        assert np.isfinite(gains[k]) and gains[k] > 0
    # the plan scored under T itself is model_gains' planner figure
    assert round(score.efficiency(best.rates, best.N) / score.uniform(), 3) == gains["planner_gain"]
    sw = statistic_swaps(sc.compiled, 16, 16, sc.trace, 1e-3, score, held, pilot_spp=2, seeds=2)
    assert sw["pilot_spp"] == 2 and 0 <= sw["seeds"] <= 2
    if sw["seeds"]:
        assert all(np.isfinite(sw[k]) and sw[k] > 0 for k in ("pilot",) + SWAPPED)


def test_the_real_jobs_scored_under_a_big_pilot_are_finite_and_their_best_n_is_no_worse():
    """realized_gains: a real job's rates and N (both rounds) scored under a big pilot's
    statistics; at its own rates the best real-valued N is never worse (Cauchy-Schwarz)."""
    from bench.efficiency_model import model_study, realized_gains
    from bench.report import scenes

    sc = scenes.load("cornell", size=(16, 16))
    _, _, _, held = model_study(sc.compiled, 16, 16, sc.trace, 1e-3, truth_spp=8)
    r = realized_gains(sc.compiled, 16, 16, sc.trace, 1e-2, held, seeds=2)
    assert r["realized_seeds"] == 2
    assert np.isfinite(r["realized"]) and r["realized"] > 0
    assert r["realized_rates"] >= r["realized"] - 1e-3
    assert 0 < r["realized_pilot_share"] < 1
