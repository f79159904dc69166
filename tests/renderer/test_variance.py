"""Var[F](r) and C(r) of renderer.variance against a simulated ray tree with exact moments."""
import numpy as np
import pytest

from renderer import rates_kernel
from renderer.variance import cost, kappa, variance
from synthetic_tree import Scene, simulate, var_with_se

SCENE = Scene()
RUNS = 50_000


@pytest.mark.parametrize("rates", [
    (1, 1, 1),            # path tracing
    (4, 1, 1),            # integer splitting
    (0.6, 0.6, 0.6),      # roulette everywhere
    (2, 0.4, 0.7),        # split then roulette
    (0.5, 3, 1),          # roulette then split
    (1.7, 2.3, 0.35),     # fractional splitting (stochastic rounding) and roulette
    (1.5, 1.5, 1.5),      # fractional splitting only: the kappa term is largest here
])
def test_variance_and_cost_match_simulation(rates):
    st = SCENE.stats()
    r = np.array([rates], float)
    pred = variance(st.V0, st.Vs, st.Hs, st.p, r)[0]
    out = simulate(SCENE, rates, RUNS, np.random.default_rng(abs(hash(rates)) % 2**32))
    emp, se = var_with_se(out.Y0)
    assert abs(emp - pred) < 4.5 * se, (pred, emp, se)
    assert abs(out.Y0.mean() - SCENE.I) < 4.5 * np.sqrt(pred / RUNS)  # unbiased
    assert abs(out.rays.mean() / cost(st.t, st.p, r)[0] - 1) < 0.015


def test_exact_form_sums_to_var_f_at_path_tracing():
    st = SCENE.stats()
    assert variance(st.V0, st.Vs, st.Hs, st.p, np.ones((1, 3)))[0] == pytest.approx(SCENE.var_f, rel=1e-12)


def test_kappa_of_each_scheme():
    assert kappa(np.array([2.0, 5.0]))  == pytest.approx([0.0, 0.0])        # integer split
    assert kappa(np.array([0.3]))[0] == pytest.approx(0.7)                  # RR: 1 - q
    assert kappa(np.array([2.5]))[0] == pytest.approx(0.25 / 2.5)           # fr (1 - fr) / r


def test_kernel_formula_equals_numpy_formula():
    rng = np.random.default_rng(3)
    n, L = 200, 4
    V0, Vs, Hs = rng.random(n), rng.random((n, L)), rng.random((n, L))
    p, t = rng.random((n, L)), 1 + rng.random((n, L + 1))
    r = np.exp(rng.uniform(np.log(0.05), np.log(20), (n, L)))
    P = np.cumprod(p, axis=1)
    v = np.array([rates_kernel.pixel_variance(V0[j], Vs[j], Hs[j], P[j], r[j]) for j in range(n)])
    c = np.array([rates_kernel.pixel_cost(t[j], P[j], r[j]) for j in range(n)])
    np.testing.assert_allclose(v, variance(V0, Vs, Hs, p, r), rtol=1e-13)
    np.testing.assert_allclose(c, cost(t, p, r), rtol=1e-13)


@pytest.mark.parametrize("L", [0, 1, 2, 3, 4])
def test_the_variance_kernel_is_the_numpy_form_bit_for_bit(L):
    """variance runs renderer.variance_kernels for (n,) / (n, L) arrays: the same bytes as its
    numpy form (variance_numpy), with and without the strata's B, at integer, fractional,
    roulette and clamp-edge rates and moments over eleven orders of magnitude."""
    from renderer.variance import variance_numpy
    rng = np.random.default_rng(L)
    n = 2000
    V0 = rng.random(n)
    Vs = rng.random((n, L)) * rng.choice([1.0, 1e-8, 1e3], (n, L))
    Hs, p = rng.random((n, L)), rng.random((n, L))
    r = rng.choice([0.05, 0.3, 1.0, 1.5, 2.0, 3.7, 4.0, 5.5, 20.0], (n, L)) * rng.choice([1.0, 1.0 + 1e-9], (n, L))
    B = (rng.random((n, 3)) - 0.3) * 2.0
    for b in (None, B):
        np.testing.assert_array_equal(variance(V0, Vs, Hs, p, r, b), variance_numpy(V0, Vs, Hs, p, r, b))


@pytest.mark.parametrize("L", [0, 1, 2, 3, 4])
def test_the_cost_kernel_is_the_numpy_form_bit_for_bit(L):
    """cost runs renderer.variance_kernels.cost_into for (n, L + 1) / (n, L) arrays: the same
    bytes as its numpy form (cost_numpy), at roulette, split and clamp-edge rates, survival 0-1
    and ray costs over six orders of magnitude; other shapes still broadcast through numpy."""
    from renderer.variance import cost_numpy
    rng = np.random.default_rng(100 + L)
    n = 2000
    t = rng.random((n, L + 1)) * rng.choice([1.0, 1e-3, 1e3], (n, L + 1))
    p = rng.choice([0.0, 0.37, 1.0], (n, L)) * rng.random((n, L)) ** 0.1
    r = rng.choice([0.05, 0.3, 1.0, 1.5, 2.0, 3.7, 20.0], (n, L)) * rng.choice([1.0, 1.0 + 1e-9], (n, L))
    got = cost(t, p, r)
    assert got.tobytes() == cost_numpy(t, p, r).tobytes()
    one = cost(t[0], p[0], r[0])  # one pixel's rows: the numpy form
    assert np.shape(one) == () and float(one) == got[0]
