"""Exact coordinate descent (renderer.rates) against brute-force minimisation of Var*C."""
from types import SimpleNamespace

import numpy as np
import pytest

from renderer import rates_kernel
from renderer.rates import RateSettings, cheapest_rates, optimal_rates, tightened_rates
from renderer.variance import cost, variance
from synthetic_tree import Scene


def objective(st, r):
    return variance(st.V0, st.Vs, st.Hs, st.p, r) * cost(st.t, st.p, r)


def grid_minimum(st, s: RateSettings, n=101, refinements=3):
    """Brute force over a geometric grid of [r_min, r_max]^3 (with every integer, where the exact
    objective has kinks), refined three times around the best point; C <= max_rays enforced."""
    one = lambda x: np.asarray(x)[:1]  # noqa: E731
    g = np.unique(np.r_[np.geomspace(s.r_min, s.r_max, n), np.arange(1, int(s.r_max) + 1)])
    axes = [g] * 3
    for _ in range(refinements + 1):
        mesh = np.meshgrid(*axes, indexing="ij")
        r = np.stack([m.ravel() for m in mesh], axis=1)
        rep = lambda a: np.repeat(one(a), r.shape[0], axis=0)  # noqa: E731
        big = SimpleNamespace(V0=rep(st.V0), Vs=rep(st.Vs), Hs=rep(st.Hs), p=rep(st.p), t=rep(st.t))
        q = np.where(cost(big.t, big.p, r) <= s.max_rays, objective(big, r), np.inf)
        best = r[np.argmin(q)]
        new_axes = []
        for ax, x in zip(axes, best):
            i = np.searchsorted(ax, x)
            lo, hi = ax[max(i - 2, 0)], ax[min(i + 2, ax.size - 1)]
            new_axes.append(np.unique(np.r_[np.linspace(lo, hi, 61),
                                            np.arange(np.ceil(lo), np.floor(hi) + 1), x]))
        axes = new_axes
    return best, float(q.min())


def rr_invalid_pixel():
    """Hard case 9: large expected value of the level-2 ray (H*_1) with small V: the RR-branch
    optimum of level 2 is not valid (A - D <= 0) and the split branch wants r < 1: kink, r = 1."""
    return SimpleNamespace(V0=np.array([0.5]), Vs=np.array([[0.4, 0.05, 0.02]]),
                           Hs=np.array([[0.3, 2.0, 0.01]]), p=np.array([[0.9, 0.8, 0.7]]),
                           t=np.ones((1, 4)))


PIXELS = {
    "edge": Scene().stats(),
    "other seed": Scene(seed=3).stats(),
    "bright light": Scene(seed=11, bright=40).stats(),
    "no sky": Scene(seed=5, sky=0.0).stats(t=(1, 2, 2, 4)),
    "rr invalid": rr_invalid_pixel(),
}


@pytest.mark.parametrize("name", PIXELS)
def test_coordinate_descent_equals_grid_minimum(name):
    st, s = PIXELS[name], RateSettings(max_rays=1e9)
    r = optimal_rates(st, s)
    _, q_grid = grid_minimum(st, s)
    q = objective(st, r)[0]
    assert np.all(np.isfinite(r))
    assert abs(q - q_grid) <= 1e-4 * q_grid, (r, q, q_grid)


def test_rr_invalid_level_gets_rate_one():
    st = rr_invalid_pixel()
    r = optimal_rates(st, RateSettings())
    assert r[0, 1] == 1.0
    # the paper's naive closed form would take a square root of a negative coefficient here:
    # with RR at 2, c_1 = V_1 + H_0 - p_2 H_1 < 0
    c1 = st.Vs[0, 0] + st.Hs[0, 0] - st.p[0, 1] * st.Hs[0, 1]
    assert c1 < 0


def test_breadth_cap_binds_and_is_near_grid_optimum():
    """Smooth pixel (hard case 4): uncapped it wants 20 x 3.8 x 3.1 rays (C ~ 214); with
    max_rays = 64 the coupled constraint is solved by the Lagrange search. Measured 0.26% above
    the grid optimum (the integer kinks make the capped problem combinatorial)."""
    st, s = Scene(smooth=True).stats(), RateSettings()
    r = optimal_rates(st, s)
    c = cost(st.t, st.p, r)[0]
    assert c <= s.max_rays * (1 + 1e-9)
    _, q_grid = grid_minimum(st, s)
    assert objective(st, r)[0] <= q_grid * 1.005


def test_rates_inside_clamps_for_random_pixels():
    rng = np.random.default_rng(5)
    n, L = 500, 3
    st = SimpleNamespace(V0=rng.random(n) ** 4, Vs=rng.random((n, L)) ** 4, Hs=rng.random((n, L)) ** 2,
                         p=rng.random((n, L)), t=1 + rng.random((n, L + 1)))
    s = RateSettings(r_min=0.1, r_max=8.0, max_rays=16.0)
    r = optimal_rates(st, s)
    assert np.all(np.isfinite(r)) and r.min() >= 0.1 and r.max() <= 8.0
    assert np.all(cost(st.t, st.p, r) <= 16.0 * (1 + 1e-9))
    # never worse than path tracing (the start point, which is feasible here)
    assert np.all(objective(st, r) <= objective(st, np.ones((n, L))) * (1 + 1e-12))


def test_best_rate_is_the_one_dimensional_global_minimum():
    rng = np.random.default_rng(8)
    xs = np.unique(np.r_[np.geomspace(0.05, 20, 20001), np.arange(1, 21)])
    for _ in range(50):
        A, B, D = rng.random(3) ** 3
        a, b = 0.5 + rng.random(2)
        for lam in (-1.0, 0.1 + 5 * rng.random()):
            r = rates_kernel.best_rate(A, B, D, a, b, lam, 0.05, 20.0)
            q = np.array([rates_kernel._objective(A, B, D, a, b, lam, x) for x in xs])
            assert rates_kernel._objective(A, B, D, a, b, lam, r) <= q.min() * (1 + 1e-9)


@pytest.mark.parametrize("seed", [7, 3, 11])
def test_tightened_rates_spend_the_slack_and_nothing_more(seed):
    """A small slack (N rounded up): one rate lowered until Var meets the target exactly, for
    less cost; a pixel with no target, or one its rates miss, keeps them."""
    st = Scene(seed=seed).stats(n=3)
    r0 = optimal_rates(st)
    v0 = variance(st.V0, st.Vs, st.Hs, st.p, r0)
    target = np.array([1.6 * v0[0], 0.0, 0.5 * v0[2]])
    r = tightened_rates(st, target, r0)
    v = variance(st.V0, st.Vs, st.Hs, st.p, r)
    assert v[0] <= target[0] and v[0] == pytest.approx(target[0], rel=1e-5)
    assert cost(st.t, st.p, r)[0] < cost(st.t, st.p, r0)[0]
    np.testing.assert_array_equal(r[1:], r0[1:])
    # within 1% of the full search's cost on these trees
    full = cheapest_rates(st, np.array([target[0], 0.0, 0.0]), r0)
    assert cost(st.t, st.p, r)[0] <= cost(st.t, st.p, full)[0] * 1.01


def test_cheapest_rates_meet_target_at_least_cost():
    st = Scene().stats()
    r0 = optimal_rates(st)
    v0 = variance(st.V0, st.Vs, st.Hs, st.p, r0)[0]
    target = np.array([3.0 * v0])
    r = cheapest_rates(st, target, r0)
    v = variance(st.V0, st.Vs, st.Hs, st.p, r)[0]
    assert v <= target[0] * (1 + 1e-12)
    assert cost(st.t, st.p, r)[0] < cost(st.t, st.p, r0)[0]
    # brute force: nothing on a grid is feasible and cheaper by more than 1%
    g = np.geomspace(0.05, 20, 61)
    mesh = np.stack([m.ravel() for m in np.meshgrid(g, g, g, indexing="ij")], axis=1)
    rep = lambda a: np.repeat(np.asarray(a), mesh.shape[0], axis=0)  # noqa: E731
    vg = variance(rep(st.V0), rep(st.Vs), rep(st.Hs), rep(st.p), mesh)
    cg = cost(rep(st.t), rep(st.p), mesh)
    assert cost(st.t, st.p, r)[0] <= cg[vg <= target[0]].min() * 1.01


def test_one_level_cheapest_rates_are_the_lowest_feasible_rate():
    """One modelled level (the mountains): cheapest_rates and tightened_rates take the exact
    lowest feasible rate (renderer.rates_kernel._lowest_feasible_one_level); on a dense grid of
    rates nothing feasible is cheaper, across the roulette branch, the split branch's bumps
    between integers (D > 0) and the breadth cap."""
    rng = np.random.default_rng(11)
    n = 400
    st = SimpleNamespace(V0=rng.random(n) * 0.2, Vs=rng.random((n, 1)) * rng.choice([0.01, 1.0, 10.0], (n, 1)),
                         Hs=rng.random((n, 1)) * rng.choice([0.0, 1.0, 5.0], (n, 1)),
                         p=rng.uniform(0.2, 1.0, (n, 1)), t=rng.uniform(1.0, 3.0, (n, 2)))
    settings = RateSettings(max_rays=30.0)
    r0 = optimal_rates(st, settings)
    v0 = variance(st.V0, st.Vs, st.Hs, st.p, r0)
    target = v0 * rng.choice([1.02, 1.5, 3.0, 20.0], n)
    grid = np.linspace(settings.r_min, settings.r_max, 200_001)[:, None]
    for r in (cheapest_rates(st, target, r0, settings), tightened_rates(st, target, r0, settings)):
        v, c = variance(st.V0, st.Vs, st.Hs, st.p, r), cost(st.t, st.p, r)
        assert np.all(v <= target * (1 + 1e-9)) and np.all(c <= cost(st.t, st.p, r0) * (1 + 1e-12))
        assert np.all((settings.r_min <= r) & (r <= settings.r_max))
        for j in range(0, n, 8):
            rep = lambda a: np.repeat(np.asarray(a)[j:j + 1], grid.shape[0], axis=0)  # noqa: E731
            vg = variance(rep(st.V0), rep(st.Vs), rep(st.Hs), rep(st.p), grid)
            cg = cost(rep(st.t), rep(st.p), grid)
            ok = (vg <= target[j]) & (cg <= settings.max_rays)
            assert c[j] <= cg[ok].min() * (1 + 1e-5), j


def test_threads_do_not_change_the_rates(monkeypatch):
    """The per-pixel searches on blocks of pixels across threads give the same bytes as one
    thread over all pixels (every pixel's search is its own)."""
    monkeypatch.setattr("renderer.workpool.MIN_PARALLEL_PIXELS", 0)  # threads at this small size too
    rng = np.random.default_rng(4)
    n = 3 * 512 + 77  # several blocks, the last one short
    st = SimpleNamespace(V0=rng.random(n) * 0.1, Vs=rng.random((n, 2)) * 0.05, Hs=rng.random((n, 2)),
                         p=rng.uniform(0.2, 1.0, (n, 2)), t=rng.uniform(1.0, 3.0, (n, 3)))
    one, two = RateSettings(threads=1), RateSettings(threads=2)
    r1, r2 = optimal_rates(st, one), optimal_rates(st, two)
    assert r1.tobytes() == r2.tobytes()
    v = variance(st.V0, st.Vs, st.Hs, st.p, r1)
    target = v * rng.choice([0.0, 1.3, 5.0], n)
    assert cheapest_rates(st, target, r1, one).tobytes() == cheapest_rates(st, target, r1, two).tobytes()
    assert tightened_rates(st, target, r1, one).tobytes() == tightened_rates(st, target, r1, two).tobytes()
