"""Numba kernels of the rate optimiser: exact coordinate descent, per pixel (method.md (f)).

Orchestration and settings live in `renderer.rates`; this module only holds the compiled loops.

With all rates but r_k fixed, the exact variance of `renderer.variance` and the cost are

    Var(r) = A + B / r + D * fr (1 - fr) / r^2        C(r) = a + b r

(A: levels < k; B: level k's V* and all deeper terms, times r_k; D = P_k H*_{k-1} / R_{k-1};
fr = frac(r), = r on the roulette branch r < 1). Two objectives are minimised over r in [lo, hi]:
  product  Q = Var * C                 (the efficiency, method.md (f); lam < 0 selects it)
  sum      Q = C + lam * Var           (Lagrangian of "min C subject to Var <= target", hard case 4)
The 1-D minimum is found exactly, which is the split / roulette / 1 rule made robust to clamps:
  - roulette branch r < 1: fr = r, so Var = (A - D) + (B + D) / r, closed-form optimum;
    if A - D <= 0 (the ray's expected value is too large for RR, hard case 9) Q falls on (0, 1)
    and the branch's best point is r = 1;
  - split branch r >= 1: Var >= A + B / r with equality at integers, and the ideal objective is
    unimodal, so the exact optimum lies in the integer interval [floor(r_s), floor(r_s) + 1] around
    the ideal optimum r_s; inside it Q' = 0 is a cubic c3 r^3 + c1 r + c0 with c0 >= 0, convex when
    c3 > 0, whose larger root is the only interior minimum (found by bisection);
  - compare the candidates by the exact objective.
Each step therefore never increases Q, kinks at r = 1 and at integers are exact, and clamps
(r_min, r_max, the breadth cap C <= cap) are hard bounds.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

_BISECT_STEPS = 80


@njit(cache=True, inline="always")
def _rounding_term(r):
    """fr (1 - fr) / r^2: the stochastic-rounding term of Var per unit of D (kappa / r)."""
    fr = r if r < 1.0 else r - math.floor(r)
    return fr * (1.0 - fr) / (r * r)


@njit(cache=True, inline="always")
def _objective(A, B, D, a, b, lam, r):
    var = A + B / r + D * _rounding_term(r)
    c = a + b * r
    if lam < 0.0:
        return var * c
    return c + lam * var


@njit(cache=True)
def _cubic_larger_root(c3, c1, c0, x0, x1):
    """Interior local minimum of Q on [x0, x1] from its stationary cubic, or -1 if none.

    g(r) = c3 r^3 + c1 r + c0 with c0 >= 0 (g > 0 at r = 0+). For c3 <= 0 g is concave, so Q has
    no interior minimum. For c3 > 0 g is convex: the minimum of Q is at the larger root, where g
    crosses from - to +, on the increasing part r >= sqrt(-c1 / (3 c3))."""
    if c3 <= 0.0:
        return -1.0
    left = x0
    if c1 < 0.0:
        left = max(x0, math.sqrt(-c1 / (3.0 * c3)))
    if left >= x1:
        return -1.0
    gl = c3 * left ** 3 + c1 * left + c0
    gr = c3 * x1 ** 3 + c1 * x1 + c0
    if not (gl < 0.0 < gr):
        return -1.0
    lo, hi = left, x1
    for _ in range(_BISECT_STEPS):
        mid = 0.5 * (lo + hi)
        if mid == lo or mid == hi:
            # adjacent doubles: g(lo) < 0 <= g(hi) keeps (lo, hi) fixed in every step left, so
            # stopping here returns the same bits as the full count (~53 steps, not 80)
            break
        if c3 * mid ** 3 + c1 * mid + c0 < 0.0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


@njit(cache=True)
def best_rate(A, B, D, a, b, lam, lo, hi):
    """Global minimiser over r in [lo, hi] of the product (lam < 0) or sum (lam >= 0) objective."""
    if B + D <= 0.0 or b <= 0.0:
        # nothing at or below this level is measurable, or it costs nothing: no evidence to move
        return min(max(1.0, lo), hi)
    best_r = hi
    best_q = _objective(A, B, D, a, b, lam, hi)
    # roulette branch, r in [lo, min(1, hi)]
    if lo < 1.0:
        top = min(1.0, hi)
        a_rr, b_rr = A - D, B + D
        if lam < 0.0:
            r_rr = math.sqrt(b_rr * a / (a_rr * b)) if a_rr > 0.0 else top
        else:
            r_rr = math.sqrt(lam * b_rr / b)
        for x in (lo, top, min(max(r_rr, lo), top)):
            q = _objective(A, B, D, a, b, lam, x)
            if q < best_q:
                best_q, best_r = q, x
    # split branch, r in [max(1, lo), hi]
    bottom = max(1.0, lo)
    if bottom <= hi:
        if lam < 0.0:
            r_s = math.sqrt(B * a / (A * b)) if A > 0.0 else hi
        else:
            r_s = math.sqrt(lam * B / b)
        r_c = min(max(r_s, bottom), hi)
        n = math.floor(r_c)
        x0, x1 = max(n, bottom), min(n + 1.0, hi)
        alpha, beta, gamma = A - D, B + D * (2.0 * n + 1.0), D * n * (n + 1.0)
        if lam < 0.0:
            c3, c1, c0 = b * alpha, gamma * b - a * beta, 2.0 * a * gamma
        else:
            c3, c1, c0 = b, -lam * beta, 2.0 * lam * gamma
        for x in (x0, x1, _cubic_larger_root(c3, c1, c0, x0, x1)):
            if x >= x0:
                q = _objective(A, B, D, a, b, lam, x)
                if q < best_q:
                    best_q, best_r = q, x
    return best_r


@njit(cache=True, inline="always")
def pixel_variance(V0, Vs, Hs, P, r):
    """Exact Var[F] of one pixel (same formula as renderer.variance.variance)."""
    v = V0
    R = 1.0
    for i in range(r.size):
        R *= r[i]
        v += P[i] * (Vs[i] + _rounding_term(r[i]) * r[i] * Hs[i]) / R
    return v


@njit(cache=True, inline="always")
def pixel_cost(t, P, r):
    """Expected rays of one camera sample of one pixel (same as renderer.variance.cost)."""
    c = t[0]
    R = 1.0
    for i in range(r.size):
        R *= r[i]
        c += t[i + 1] * R * P[i]
    return c


@njit(cache=True)
def _descend(V0, Vs, Hs, P, t, r, lam, r_min, r_max, cap, max_sweeps, rtol):
    """Coordinate descent on one pixel, in place on r (L,). Returns the sweeps used."""
    L = r.size
    # r_k's step reads only the other rates: if none of them changed since it last ran (the last
    # L - 1 steps left their rate as it was), it would return r_k again (change 0), so it is
    # skipped; bit for bit the same descent (with L = 1 the confirming sweep costs nothing)
    quiet = 0
    before = r.copy()  # the rates before the sweep (the pattern move's step)
    for sweep in range(max_sweeps):
        change = 0.0
        for k in range(L):
            if sweep > 0 and quiet >= L - 1 and r[k] == r[k]:
                quiet += 1
                continue
            # terms above level k
            A = V0
            a = t[0]
            R_before = 1.0
            for i in range(k):
                R_before *= r[i]
                A += P[i] * (Vs[i] + _rounding_term(r[i]) * r[i] * Hs[i]) / R_before
                a += t[i + 1] * R_before * P[i]
            # level k and below, with r_k factored out
            B = P[k] * Vs[k]
            b = t[k + 1] * P[k]
            R_after = 1.0
            for i in range(k + 1, L):
                R_after *= r[i]
                B += P[i] * (Vs[i] + _rounding_term(r[i]) * r[i] * Hs[i]) / R_after
                b += t[i + 1] * P[i] * R_after
            B /= R_before
            D = P[k] * Hs[k] / R_before
            b *= R_before
            hi = r_max
            if b > 0.0 and cap > a:
                hi = min(hi, (cap - a) / b)
            elif b > 0.0:
                hi = r_min
            hi = max(hi, r_min)
            new = best_rate(A, B, D, a, b, lam, r_min, hi)
            change = max(change, abs(new - r[k]) / r[k])
            quiet = quiet + 1 if new == r[k] else 0
            r[k] = new
        if change <= rtol:
            return sweep + 1
        if sweep + 1 >= PATTERN_AFTER:
            quiet = 0 if _pattern_move(V0, Vs, Hs, P, t, r, before, lam, r_min, r_max, cap) else quiet
        before[:] = r
    return max_sweeps


# Sweeps of coordinate descent before each further sweep is followed by a pattern move (Hooke and
# Jeeves): where one level's variance lies mostly below another's (V_0 ~ 0 under a deep variance:
# a pilot that saw nothing of a light found only by paths, hard case 5) the optimum is a narrow
# valley along r_k r_{k+1} ~ const, and coordinate steps crawl along it: the Cornell box without
# NEE at 128^2 had 5% of its pixels take max_sweeps (200) in each of the Lagrange search's
# descents, ~1 ms a pixel, 0.8 s of its 0.8 s scheduling stage. A descent that converges within
# PATTERN_AFTER sweeps (every pixel of the report's scenes) takes no pattern move: its bits stay.
PATTERN_AFTER = 8


@njit(cache=True, inline="always")
def _objective_at(V0, Vs, Hs, P, t, r, lam):
    """The descent's objective at rates r: Var * C (lam < 0) or C + lam Var."""
    v = pixel_variance(V0, Vs, Hs, P, r)
    c = pixel_cost(t, P, r)
    return v * c if lam < 0.0 else c + lam * v


@njit(cache=True)
def _pattern_move(V0, Vs, Hs, P, t, r, before, lam, r_min, r_max, cap):
    """Extrapolate the last sweep's step (before -> r, in log rate) 2, 4, ... 2^10 times over,
    each point clamped to [r_min, r_max] and kept only within the cap; r moves to the best point
    that improves the objective. Returns whether it moved."""
    best = _objective_at(V0, Vs, Hs, P, t, r, lam)
    trial = r.copy()
    best_r = r.copy()
    moved = False
    scale = 2.0
    for _ in range(10):
        for k in range(r.size):
            trial[k] = min(max(r[k] * (r[k] / before[k]) ** scale, r_min), r_max)
        if pixel_cost(t, P, trial) > cap:
            break
        q = _objective_at(V0, Vs, Hs, P, t, trial, lam)
        if not (q < best):
            break
        best = q
        best_r[:] = trial
        moved = True
        scale *= 2.0
    if moved:
        r[:] = best_r
    return moved


# constraint kinds of _lagrange_search
VAR_BOUND = 0  # min C subject to Var <= bound (N fixed, hard case 4); feasible for large lam
COST_BOUND = 1  # min Var*C subject to C <= bound (breadth cap); feasible for small lam


@njit(cache=True, inline="always")
def _feasible_score(V0, Vs, Hs, P, t, r, kind, bound):
    """(feasible, score to minimise) of rates r for a constraint kind."""
    v = pixel_variance(V0, Vs, Hs, P, r)
    c = pixel_cost(t, P, r)
    if kind == VAR_BOUND:
        return v <= bound, c
    return c <= bound, v * c


@njit(cache=True)
def _lagrange_search(V0, Vs, Hs, P, t, r, kind, bound, r_min, r_max, cap, max_sweeps, rtol):
    """Constrained optimum by bisection in log(lam) on the Lagrangian C + lam Var.

    Var(r_lam) falls and C(r_lam) grows with lam, so feasibility is monotone in lam. Starts from r
    (in place) at lam = C/Var there (the stationarity condition of Var*C); r ends at the best
    feasible rates seen, or is left unchanged if none was feasible and better."""
    start = r.copy()
    trial = r.copy()
    ok, best_s = _feasible_score(V0, Vs, Hs, P, t, r, kind, bound)
    if not ok:
        best_s = np.inf
    v = pixel_variance(V0, Vs, Hs, P, r)
    if not (v > 0.0):
        return
    lam_f = pixel_cost(t, P, r) / v
    toward_feasible = 8.0 if kind == VAR_BOUND else 0.125
    found = False
    lam_missed = np.nan  # the last lam of this walk whose rates were infeasible
    for _ in range(60):
        trial[:] = start
        _descend(V0, Vs, Hs, P, t, trial, lam_f, r_min, r_max, cap, max_sweeps, rtol)
        ok, sc = _feasible_score(V0, Vs, Hs, P, t, trial, kind, bound)
        if ok:
            found = True
            break
        lam_missed = lam_f
        lam_f *= toward_feasible
    if not found:
        return
    if sc < best_s:
        best_s = sc
        r[:] = trial
    lam_i = lam_f
    bracketed = False
    for _ in range(60):
        lam_i /= toward_feasible
        if lam_i == lam_missed:
            # the walk above already descended from `start` at this lam and missed: the same
            # descent would miss again
            bracketed = True
            break
        trial[:] = start
        _descend(V0, Vs, Hs, P, t, trial, lam_i, r_min, r_max, cap, max_sweeps, rtol)
        ok, sc = _feasible_score(V0, Vs, Hs, P, t, trial, kind, bound)
        if not ok:
            bracketed = True
            break
        lam_f = lam_i
        if sc < best_s:
            best_s = sc
            r[:] = trial
    if not bracketed:
        return
    for _ in range(50):
        lam = math.sqrt(lam_f * lam_i)
        trial[:] = r
        _descend(V0, Vs, Hs, P, t, trial, lam, r_min, r_max, cap, max_sweeps, rtol)
        ok, sc = _feasible_score(V0, Vs, Hs, P, t, trial, kind, bound)
        if ok:
            lam_f = lam
            if sc < best_s:
                best_s = sc
                r[:] = trial
        else:
            lam_i = lam
        # 1e-3 in lambda is far below the noise of the pilot estimates the rates come from
        if max(lam_f, lam_i) <= min(lam_f, lam_i) * (1.0 + 1e-3):
            break


@njit(cache=True, inline="always")
def _lowest_feasible(V0, Vs, Hs, P, t, r, k, bound, r_min):
    """Smallest r_k in [r_min, r[k]] with Var <= bound, the other rates fixed (bisection; r[k]
    itself must be feasible). r is restored; returns the rate."""
    keep = r[k]
    r[k] = r_min
    if pixel_variance(V0, Vs, Hs, P, r) <= bound:
        r[k] = keep
        return r_min
    lo, hi = r_min, keep
    for _ in range(_BISECT_STEPS):
        r[k] = 0.5 * (lo + hi)
        if pixel_variance(V0, Vs, Hs, P, r) <= bound:
            hi = r[k]
        else:
            lo = r[k]
        # 1e-7 of the rate: far below the pilot's noise, and ~24 steps instead of 40
        if hi - lo <= 1e-7 * hi:
            break
    r[k] = keep
    return hi


@njit(cache=True)
def _tighten(V0, Vs, Hs, P, t, r, bound, r_min):
    """Spend the slack a feasible r (Var < bound) leaves: lower one rate at a time, the one that
    saves the most cost, to where Var meets the bound. The Lagrangian's minimiser jumps across
    the kinks of Var (r = 1, integers), so the search can end strictly inside the constraint
    (Scene() of the tests at N = 2: Var 0.89 of the bound); C grows with every r_k, so this
    only lowers the cost, and every point taken is feasible."""
    for _ in range(r.size):
        base = pixel_cost(t, P, r)
        best_k, best_c, best_r = -1, base * (1.0 - 1e-12), 0.0
        for k in range(r.size):
            x = _lowest_feasible(V0, Vs, Hs, P, t, r, k, bound, r_min)
            keep = r[k]
            r[k] = x
            c = pixel_cost(t, P, r)
            r[k] = keep
            if c < best_c:
                best_k, best_c, best_r = k, c, x
        if best_k < 0:
            return
        r[best_k] = best_r
        if best_r > r_min:
            return  # Var meets the bound: no slack left for another rate to spend


@njit(cache=True)
def _efficient_one(V0, Vs, Hs, P, t, r, r_min, r_max, cap, max_sweeps, rtol):
    """Var*C optimum of one pixel with C <= cap, into r (L,).

    Coordinate descent with the cap as a per-coordinate bound gets stuck on the coupled
    constraint (the first level takes the whole budget: measured 70% worse than the grid optimum
    on the smooth pixel), so when the uncapped optimum breaks the cap the capped problem is also
    solved as min Var at C <= cap by the Lagrange search, and the better feasible result wins."""
    r[:] = 1.0
    _descend(V0, Vs, Hs, P, t, r, -1.0, r_min, r_max, np.inf, max_sweeps, rtol)
    if pixel_cost(t, P, r) <= cap:
        return
    uncapped = r.copy()
    r[:] = 1.0
    if pixel_cost(t, P, r) > cap:
        r[:] = r_min
    _descend(V0, Vs, Hs, P, t, r, -1.0, r_min, r_max, cap, max_sweeps, rtol)
    ok, best_s = _feasible_score(V0, Vs, Hs, P, t, r, COST_BOUND, cap)
    if not ok:
        best_s = np.inf
    trial = uncapped.copy()
    _lagrange_search(V0, Vs, Hs, P, t, trial, COST_BOUND, cap, r_min, r_max, np.inf,
                     max_sweeps, rtol)
    ok, sc = _feasible_score(V0, Vs, Hs, P, t, trial, COST_BOUND, cap)
    if ok and sc < best_s:
        r[:] = trial


@njit(cache=True, nogil=True)
def optimise_efficiency(V0, Vs, Hs, P, t, r_min, r_max, cap, max_sweeps, rtol, out):
    """Rates minimising Var * C with C <= cap for every pixel; out (n, L) is overwritten."""
    for j in range(V0.size):
        if Vs.shape[1] == 1:
            # one level within the cap: _efficient_one's first descent is this one step (from
            # r = 1, uncapped: hi = r_max; the products and quotients by R = 1 it skips are
            # exact), the same bits without the per-pixel call, whose arrays' reference counts
            # took ~3/4 of the mountains' rate search (4096 one-level blocks: 0.72 -> 0.15 ms)
            x = best_rate(V0[j], P[j, 0] * Vs[j, 0], P[j, 0] * Hs[j, 0], t[j, 0], t[j, 1] * P[j, 0],
                          -1.0, r_min, r_max)
            if t[j, 0] + t[j, 1] * x * P[j, 0] <= cap:
                out[j, 0] = x
                continue
        _efficient_one(V0[j], Vs[j], Hs[j], P[j], t[j], out[j], r_min, r_max, cap,
                       max_sweeps, rtol)


@njit(cache=True, inline="always")
def _variance_one(V0, Vs0, Hs0, P0, r):
    """pixel_variance at one level (L = 1), of scalars: the same arithmetic (R = 1 * r is r)."""
    return V0 + P0 * (Vs0 + _rounding_term(r) * r * Hs0) / r


@njit(cache=True, inline="always")
def _lowest_one(V0, Vs0, Hs0, P0, t0, t1, r0, bound, r_min, r_max, cap):
    """One modelled level (L = 1): the cheapest rate with Var <= bound is its lowest feasible
    rate (C = a + b r grows with r), found exactly instead of by the Lagrange search: returned if
    it is in [r_min, the cap's bound] and no costlier than the current rate r0, else r0.
    Scalars in and out: the per-pixel loops call it without array views, whose reference counts
    cost more than the closed form (tighten_all on the low mountain's 4096 blocks: ~2x).

    Var = A + B / r + D fr (1 - fr) / r^2 (module docstring, k = 1: A = V0, B = P V*, D = P H*).
    On the roulette branch Var = (A - D) + (B + D) / r falls with r: closed form. On the split
    branch Var at an integer n is A + B / n, and between integers it lies above A + B / r with
    one bump, so below the lowest feasible integer n the feasible part of (n - 1, n) is one
    interval [x, n], x the root of a quadratic. No allocation, no iteration: ~0.1 us per pixel
    against ~2.4 for the search (low mountain 128^2 at relMSE 1e-3: 6000 pixels at N = 1)."""
    A, B, D = V0, P0 * Vs0, P0 * Hs0
    a, b = t0, t1 * P0
    hi = r_max
    if b > 0.0:
        hi = min(hi, (cap - a) / b) if cap > a else r_min
    hi = max(hi, r_min)
    if not (bound > A):
        return r0  # no rate brings Var down to A or below
    if bound > A - D and (B + D) <= (bound - A + D):  # feasible at r = 1: roulette branch
        low = max((B + D) / (bound - A + D), r_min)
    else:
        n = max(2.0, math.ceil(B / (bound - A)))
        if A + B / n > bound:  # the ceil's rounding
            n += 1.0
        elif n > 2.0 and A + B / (n - 1.0) <= bound:
            n -= 1.0
        # on (m, m + 1), m = n - 1, fr = r - m: r^2 (Var - bound) is the quadratic
        # (A - bound - D) r^2 + (B + D (2m + 1)) r - D m (m + 1), > 0 at m and <= 0 at n: its one
        # root there is the crossing (D = 0: the root B / (bound - A) of the smooth Var)
        m = n - 1.0
        qa, qb, qc = A - bound - D, B + D * (2.0 * m + 1.0), -D * m * (m + 1.0)
        low = n
        disc = math.sqrt(max(qb * qb - 4.0 * qa * qc, 0.0))
        q = -0.5 * (qb + math.copysign(disc, qb))  # the roots without cancellation
        for root in (qc / q if q != 0.0 else n, q / qa if qa != 0.0 else n):
            if m < root < low:
                low = root
        low = max(low, r_min)
    if low > hi:
        return r0
    c_keep = t0 + t1 * r0 * P0  # pixel_cost at one level, the same arithmetic
    x = low
    for _ in range(4):  # the closed forms land on Var = bound up to rounding: a few ulps above
        if _variance_one(V0, Vs0, Hs0, P0, x) <= bound:
            break
        x *= 1.0 + 1e-12
    if not (x <= hi and _variance_one(V0, Vs0, Hs0, P0, x) <= bound and t0 + t1 * x * P0 <= c_keep):
        return r0
    return x


@njit(cache=True, nogil=True)
def optimise_min_cost(V0, Vs, Hs, P, t, target, r_min, r_max, cap, max_sweeps, rtol, rates):
    """For every pixel: cheapest rates with Var <= target[j] (and C <= cap), in place on rates.

    rates (n, L) holds feasible start rates (the Var*C optimum); pixels whose start misses the
    target, or has zero variance, keep it; the result is never costlier than the start."""
    floor = np.empty(Vs.shape[1])
    for j in range(V0.size):
        # every rate at r_min is the cheapest point there is (C grows with each r_i): where it
        # meets the target (sky, flat emitters, loose tolerances) the search has nothing to find
        floor[:] = r_min
        if not (target[j] > 0.0):
            continue  # no target (the caller's "leave this pixel"): no rates can reach Var <= 0
        if not (pixel_variance(V0[j], Vs[j], Hs[j], P[j], rates[j]) > 0.0):
            continue  # nothing measured: keep the start rates (as _lagrange_search does)
        if pixel_variance(V0[j], Vs[j], Hs[j], P[j], floor) <= target[j]:
            if pixel_cost(t[j], P[j], floor) <= pixel_cost(t[j], P[j], rates[j]):
                rates[j, :] = floor
            continue
        if Vs.shape[1] == 1:
            rates[j, 0] = _lowest_one(V0[j], Vs[j, 0], Hs[j, 0], P[j, 0], t[j, 0], t[j, 1],
                                      rates[j, 0], target[j], r_min, r_max, cap)
            continue
        _lagrange_search(V0[j], Vs[j], Hs[j], P[j], t[j], rates[j], VAR_BOUND, target[j],
                         r_min, r_max, cap, max_sweeps, rtol)
        if pixel_variance(V0[j], Vs[j], Hs[j], P[j], rates[j]) <= target[j]:
            _tighten(V0[j], Vs[j], Hs[j], P[j], t[j], rates[j], target[j], r_min)


@njit(cache=True, nogil=True)
def tighten_all(V0, Vs, Hs, P, t, target, r_min, rates):
    """For every pixel with target[j] > 0 that its rates meet: lower them to Var = target[j]
    by `_tighten` alone, in place (the cheap step for a small slack: at N >= 2 rounded up the
    slack is below 1/2, and the Lagrange search costs ~30 us per pixel; on the synthetic trees
    tightening alone came within 0.5% of its cost, 5% on the smooth one)."""
    for j in range(V0.size):
        if not (target[j] > 0.0):
            continue
        if Vs.shape[1] == 1:  # exact, and no slower: the lowest feasible rate below r (scalars)
            r0 = rates[j, 0]
            if _variance_one(V0[j], Vs[j, 0], Hs[j, 0], P[j, 0], r0) <= target[j]:
                rates[j, 0] = _lowest_one(V0[j], Vs[j, 0], Hs[j, 0], P[j, 0], t[j, 0], t[j, 1], r0,
                                          target[j], r_min, r0, np.inf)
        elif pixel_variance(V0[j], Vs[j], Hs[j], P[j], rates[j]) <= target[j]:
            _tighten(V0[j], Vs[j], Hs[j], P[j], t[j], rates[j], target[j], r_min)
