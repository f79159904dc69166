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
    lowest feasible rate (renderer.rates_kernel._lowest_one); on a dense grid of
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


@pytest.mark.parametrize("blocks", [True, False])
def test_threads_do_not_change_the_rates(monkeypatch, blocks):
    """The per-pixel searches on blocks of pixels across threads give the same bytes as one
    thread over all pixels (every pixel's search is its own); also below MIN_PARALLEL_PIXELS,
    where a search over SPLIT_PIXELS or more is cut into one piece per thread."""
    if blocks:
        monkeypatch.setattr("renderer.workpool.MIN_PARALLEL_PIXELS", 0)  # threads at this small size too
    else:
        monkeypatch.setattr("renderer.rates.SPLIT_PIXELS", 1024)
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


def _strata_pixels(seed: int, n: int = 300):
    """Random pixels of two levels with stratified-children statistics B (n, K_MODEL - 1): B(k)
    rising in k toward a share of V_1 (what a grid's finer cells do), some negative (a noisy
    pilot's estimates)."""
    from renderer.strata import K_MODEL
    rng = np.random.default_rng(seed)
    V1 = rng.uniform(0.05, 2.0, n)
    share = rng.uniform(-0.1, 0.9, n)[:, None] * (1.0 - 1.0 / np.arange(2, K_MODEL + 1))[None, :]
    return SimpleNamespace(V0=rng.uniform(0.01, 1.0, n), Vs=np.c_[V1, rng.uniform(0.0, 0.5, n)],
                           Hs=rng.uniform(0.0, 1.0, (n, 2)), p=rng.uniform(0.3, 1.0, (n, 2)),
                           t=np.c_[np.ones(n), rng.uniform(1.0, 3.0, (n, 2))], B=share * V1[:, None])


@pytest.mark.parametrize("seed", [1, 2])
def test_the_strata_step_raises_r1_toward_the_stratified_optimum(seed):
    """With B given, optimal_rates raises r_1 for stratified children (renderer.
    strata_rates_kernel) on the image-wide share of V_1 (strata_choice): never below the
    independent children's r_1, never above max(it, K_MODEL), never worse than it under the
    strata's variance with that B, within 1% of a fine grid over [r_1, K_MODEL] (the other rates
    fixed) in 99% of the pixels and 3% in all, inside the clamps and the breadth cap; the other
    rates unchanged."""
    from renderer.rates import strata_choice
    from renderer.strata import K_MODEL
    st = _strata_pixels(seed)
    s = RateSettings(max_rays=12.0)
    plain = optimal_rates(SimpleNamespace(**{k: v for k, v in vars(st).items() if k != "B"}), s)
    got = optimal_rates(st, s)
    np.testing.assert_array_equal(got[:, 1], plain[:, 1])
    assert np.all(got[:, 0] >= plain[:, 0])
    assert np.all(got[:, 0] <= np.maximum(plain[:, 0], K_MODEL))
    chosen = SimpleNamespace(**{**vars(st), "B": strata_choice(st.B, st.Vs[:, 0])})

    def q(r):
        return variance(chosen.V0, chosen.Vs, chosen.Hs, chosen.p, r, chosen.B) * cost(chosen.t, chosen.p, r)

    q_got, q_plain = q(got), q(plain)
    assert np.all(q_got <= q_plain * (1 + 1e-12))
    assert np.mean(q_got < q_plain * (1 - 1e-3)) > 0.1  # the strata do move r_1
    assert np.all((got >= s.r_min) & (got <= s.r_max))
    assert np.all(cost(st.t, st.p, got) <= s.max_rays * (1 + 1e-9))
    best = q_plain.copy()
    r = got.copy()
    for g in np.linspace(1.0, K_MODEL, 1201):
        r[:, 0] = g
        ok = (g >= plain[:, 0]) & (cost(st.t, st.p, r) <= s.max_rays)
        best = np.where(ok, np.minimum(best, q(r)), best)
    excess = q_got / best
    # integers and a 1/4 grid beside the best one: an interior optimum off that grid is missed
    assert np.quantile(excess, 0.99) <= 1.01 and excess.max() <= 1.03, (np.quantile(excess, 0.99), excess.max())


def test_strata_choice_is_the_image_share_of_v1_clipped():
    from renderer.rates import strata_choice
    V1 = np.array([1.0, 3.0, 0.0])
    B = np.array([[0.5, -0.4, 2.0], [1.5, 0.0, 2.0], [0.0, 0.0, 0.0]])  # shares 0.5, -0.1 -> 0, 1 -> 1
    np.testing.assert_allclose(strata_choice(B, V1), np.c_[V1 * 0.5, V1 * 0.0, V1 * 1.0])
    assert np.all(strata_choice(np.zeros((2, 3)), np.zeros(2)) == 0.0)


def test_strata_choice_kernels_are_numpys_bytes():
    """strata_choice's kernels (reduce_kernels.column_sums, strata_rates_kernel.outer_into) give
    numpy's bytes: B.sum(axis=0) of k >= 2 columns adds the rows in turn from 0.0 (signed zeros
    included), and the share times V1 (a strided column, as the optimiser passes Vs[:, 0]);
    reduce_kernels.all_finite is np.all(np.isfinite(a))."""
    from renderer.reduce_kernels import column_sums
    from renderer.rates import strata_choice

    rng = np.random.default_rng(3)
    for n in (1, 2, 7, 8, 127, 128, 129, 4096, 65537):
        for k in (2, 3, 5):
            B = rng.standard_normal((n, k)) * 10.0 ** rng.integers(-8, 8, (n, k))
            B[rng.random((n, k)) < 0.1] = -0.0
            assert column_sums(B).tobytes() == B.sum(axis=0).tobytes()
            counts = rng.integers(0, 1 << 40, (n, k))
            assert column_sums(counts).tobytes() == counts.sum(axis=0).tobytes()
            Vs = np.abs(rng.standard_normal((n, 2)))
            V1 = Vs[:, 0]
            want = V1[:, None] * np.clip(B.sum(axis=0) / max(float(V1.sum()), np.finfo(float).tiny), 0.0, 1.0)[None, :]
            assert strata_choice(B, V1).tobytes() == np.ascontiguousarray(want).tobytes()
    for a in (-np.zeros((3, 2)), -np.zeros((3, 1)), np.ones((5, 1)) / 3.0, np.zeros((0, 2))):
        assert column_sums(a).tobytes() == a.sum(axis=0).tobytes()
    from renderer.reduce_kernels import all_finite
    for a in (np.zeros(0), np.ones((3, 2)), np.array([1.0, np.inf]), np.array([[np.nan], [0.0]]),
              np.ones((4, 3))[:, 1], np.array([-np.inf]), np.array([1, 2]), np.array([1e308, -1e308])):
        assert all_finite(a) == bool(np.all(np.isfinite(a)))
