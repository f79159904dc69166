"""A synthetic ray tree with exact moments, and a simulator of the tracer's branching scheme.

Port of /work/shared/check_variance_formula.py (class Scene, simulate) reduced to what the tests
need: 3 spawning levels, discrete uniform variables (so every moment is an exact finite average),
terminations at every level, K_i = floor(r_i) + Bernoulli(frac(r_i)) children weighted 1/r_i.
`pilot_sums` runs a pilot with integer rates m and fills SampleSums / PilotSums exactly as the
tracer does (accum.py's docstrings), so the estimators of renderer.pilot can be checked against
the exact V*, H*, p.
"""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np

from renderer.accum import PilotSums, SampleSums

LEVELS = 3


class Scene:
    """e[i][prefix]: radiance a level-i ray brings back directly; s[i+1][prefix]: it spawns level
    i+1. f = e0 + s1 (e1 + s2 (e2 + s3 e3)). `bright` scales the light (12 in the check script),
    `smooth` removes almost all sub-pixel variation (V_0 ~ 0, hard case 4)."""

    def __init__(self, seed: int = 7, K0: int = 6, K: int = 8, smooth: bool = False,
                 bright: float = 12.0, sky: float = 0.3):
        rng = np.random.default_rng(seed)
        self.K0, self.K = K0, K
        e = [None] * (LEVELS + 1)
        s = [None] * (LEVELS + 2)
        e[0] = np.zeros(K0)
        s[1] = np.ones(K0, dtype=np.int64)
        albedo0 = 0.6 + 0.1 * rng.random(K0)
        if smooth:
            albedo0 = 0.65 + 0.002 * rng.random(K0)
        else:
            e[0][0] = 0.6
            s[1][0] = 0
        u1 = rng.random((K0, K))
        light1 = u1 < 1.0 / K
        sky1 = (u1 >= 1.0 / K) & (u1 < 3.0 / K)
        e[1] = albedo0[:, None] * np.where(light1, bright, np.where(sky1, sky, 0.0))
        s[2] = (~light1 & ~sky1).astype(np.int64)
        w1 = albedo0[:, None] * (0.5 + 0.1 * rng.random((K0, K)))
        u2 = rng.random((K0, K, K))
        sees = rng.random((K0, K)) < 0.25
        light2 = (u2 < 1.0 / K) & sees[..., None]
        sky2 = (u2 >= 1.0 / K) & (u2 < 4.0 / K)
        e[2] = w1[..., None] * np.where(light2, bright, np.where(sky2, 0.8, 0.0))
        s[3] = (~light2 & ~sky2).astype(np.int64)
        w2 = w1[..., None] * (0.5 + 0.1 * rng.random((K0, K, K)))
        u3 = rng.random((K0, K, K, K))
        e[3] = w2[..., None] * np.where(u3 < 0.5 / K, bright, np.where(u3 < 5.0 / K, 0.8, 0.0))
        if smooth:
            scale = albedo0 / albedo0[0]
            for i in range(1, LEVELS + 1):
                e[i] = e[i][0][None] * scale.reshape((K0,) + (1,) * i)
                if i < LEVELS:
                    s[i + 1] = np.broadcast_to(s[i + 1][0][None], s[i + 1].shape).copy()
        self.e, self.s = e, s
        self._exact()

    def _exact(self):
        e, s = self.e, self.s
        alive = [np.ones(self.K0), s[1].astype(float)]
        alive.append(alive[1][:, None] * s[2])
        alive.append(alive[2][..., None] * s[3])
        A = [e[0].astype(float)]
        for i in range(1, LEVELS + 1):
            A.append(A[i - 1][..., None] + alive[i][..., None] * e[i])
        g = [None] * (LEVELS + 1)
        g[LEVELS] = A[LEVELS]
        for i in range(LEVELS - 1, -1, -1):
            g[i] = g[i + 1].mean(axis=-1)
        self.I = float(g[0].mean())
        G = [float((gi ** 2).mean()) for gi in g]
        V = np.array([G[0] - self.I ** 2] + [G[i] - G[i - 1] for i in range(1, LEVELS + 1)])
        H = np.array([float(((g[i] - A[i]) ** 2).mean()) for i in range(LEVELS)])
        P = np.array([float(a.mean()) for a in alive])
        self.var_f = float(g[LEVELS].var())
        # per-surviving-ray ("starred") form, as renderer.pilot.LevelStats holds them
        self.V0 = float(V[0])
        self.Vs = V[1:] / P[1:]
        self.Hs = H / P[1:]
        self.p = P[1:] / P[:-1]
        # E[g_{i-1}^2] per i-th intersection: what the literal "RR zeroes all of f" would need
        self.Gs = np.array(G[:LEVELS]) / P[1:]

    def stats(self, n: int = 1, t=(1.0, 1.0, 1.0, 1.0)):
        """Exact moments as a LevelStats-like namespace for n identical pixels."""
        rep = lambda x: np.tile(np.asarray(x, float), (n, 1))  # noqa: E731
        return SimpleNamespace(V0=np.full(n, self.V0), Vs=rep(self.Vs), Hs=rep(self.Hs),
                               p=rep(self.p), t=rep(t), I=np.full(n, self.I))


def _branch(rate, size, rng):
    """K = floor(r) + Bernoulli(frac(r)) children per parent (array of rates or one rate)."""
    rate = np.broadcast_to(np.asarray(rate, float), (size,))
    fl = np.floor(rate)
    return (fl + (rng.random(size) < rate - fl)).astype(np.int64)


def simulate(sc: Scene, rates, N: int, rng, groups=None, keep_tree=False):
    """N camera samples with per-level rates (L,) or per-sample rates (N, L); 1/r weights.

    Returns Y0 (N,) camera-sample estimates, rays (N,) rays cast per sample (unit cost per ray),
    and with keep_tree the per-level parent index and child values (for pilot statistics)."""
    rates = np.asarray(rates, float)
    per_sample = rates.ndim == 2
    grp = [np.arange(N) if groups is None else groups]
    root = np.arange(N)
    x0 = rng.integers(sc.K0, size=N)
    prefix = [(x0,)]
    roots = [root]
    parent = [None]
    evals = [sc.e[0][x0]]
    alive = [sc.s[1][x0].astype(bool)]
    for i in range(1, LEVELS + 1):
        par = np.flatnonzero(alive[i - 1])
        r_par = rates[roots[i - 1][par], i - 1] if per_sample else rates[i - 1]
        ch_par = np.repeat(par, _branch(r_par, par.size, rng))
        xi = rng.integers(sc.K, size=ch_par.size)
        pref = tuple(a[ch_par] for a in prefix[i - 1]) + (xi,)
        prefix.append(pref)
        parent.append(ch_par)
        roots.append(roots[i - 1][ch_par])
        grp.append(grp[i - 1][ch_par])
        evals.append(sc.e[i][pref])
        if i < LEVELS:
            alive.append(sc.s[i + 1][pref].astype(bool))
    Ys = [None] * (LEVELS + 1)
    Ys[LEVELS] = evals[LEVELS]
    for i in range(LEVELS, 0, -1):
        n_par = evals[i - 1].size
        r_par = rates[roots[i - 1], i - 1] if per_sample else rates[i - 1]
        Ys[i - 1] = evals[i - 1] + np.bincount(parent[i], weights=Ys[i], minlength=n_par) / r_par
    rays = sum(np.bincount(roots[i], minlength=N) for i in range(LEVELS + 1))
    out = SimpleNamespace(Y0=Ys[0], rays=rays)
    if keep_tree:
        out.parent, out.grp, out.Ys = parent, grp, Ys
    return out


def pilot_sums(scenes, pixel_scene, P: int, m, rng, t=(1.0, 1.0, 1.0, 1.0)):
    """Pilot of P camera samples per pixel at integer rates m (L,): SampleSums, PilotSums.

    scenes: list of Scene; pixel_scene (n,) which scene each pixel shows. t: rays counted per
    level-i ray (e.g. 2 for continuation + shadow ray), so the cost estimates can be checked."""
    pixel_scene = np.asarray(pixel_scene)
    n = pixel_scene.size
    ss, ps = SampleSums.zeros(n), PilotSums.zeros(n, LEVELS)
    for k, sc in enumerate(scenes):
        pix = np.flatnonzero(pixel_scene == k)
        if pix.size == 0:
            continue
        groups = np.repeat(np.arange(pix.size), P)
        out = simulate(sc, m, pix.size * P, rng, groups=groups, keep_tree=True)
        y = out.Y0.reshape(pix.size, P)
        ss.count[pix] = P
        ss.mean[pix] = y.mean(axis=1)
        ss.m2[pix] = ((y - y.mean(axis=1, keepdims=True)) ** 2).sum(axis=1)
        ss.sum_rgb[pix] = y.sum(axis=1)[:, None]
        ps.rays[pix, 0] = np.round(t[0] * P)
        for i in range(1, LEVELS + 1):
            mi = m[i - 1]
            par, Y = out.parent[i], out.Ys[i]
            n_nodes = out.Ys[i - 1].size
            cnt = np.bincount(par, minlength=n_nodes)
            has = cnt > 0
            zbar = np.bincount(par, weights=Y, minlength=n_nodes) / mi
            dev = Y - zbar[par]
            s2 = (np.bincount(par, weights=dev * dev, minlength=n_nodes) / (mi - 1))[has]
            g = out.grp[i - 1][has]
            ps.s2_sum[pix, i] = np.bincount(g, weights=s2, minlength=pix.size)
            ps.h_sum[pix, i] = np.bincount(g, weights=zbar[has] ** 2 - s2 / mi, minlength=pix.size)
            ps.n_int[pix, i] = np.bincount(g, minlength=pix.size)
            ps.n_par[pix, i] = np.bincount(out.grp[i - 1], minlength=pix.size)
            ps.rays[pix, i] = np.round(t[i] * np.bincount(out.grp[i], minlength=pix.size))
        ss.rays[pix] = ps.rays[pix].sum(axis=1)
    return ss, ps


def var_with_se(y: np.ndarray) -> tuple[float, float]:
    """Sample variance and its standard error (from the 4th central moment)."""
    n = y.size
    d = y - y.mean()
    s2 = float((d * d).sum() / (n - 1))
    m4 = float((d ** 4).mean())
    return s2, math.sqrt(max(m4 - s2 * s2 * (n - 3) / (n - 1), 0.0) / n)
