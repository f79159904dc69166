"""How much faster than uniform can rendering to a tolerance be, and what does the pilot cost of it?

    python bench/efficiency_model.py [--scene examples/cornell.json] [--size 64] [--truth-spp 256]
                                     [--pilot 6 --pilot 16 ...] [--target 1e-3] [--no-nee]

A model study, not a timing: every figure is in rays and comes from the variance model
(renderer.variance), which tests/renderer/test_prediction.py checks against measured variances
(median ratio 1.02 Cornell, 1.18 low mountain). A big pilot of --truth-spp samples per pixel gives
"true" per-pixel level statistics T; each plan (rates, N per pixel) is then scored by T:

    relMSE(plan) = mean_p Var_T(p; r_p) / N_p / (I_p^2 + eps)     rays(plan) = sum_p N_p C_T(p; r_p)

Efficiency is 1 / (relMSE * rays), which does not depend on the overall sample count, so plans
are compared at equal error. "gain" is a plan's efficiency over uniform path tracing (rates 1,
the same N everywhere) under the same T:
  planner      the default planner (renderer.budget.plan) fed T as exact pilot statistics: its
               rates, its integer N with n_min and clamps; one big pilot, the pilot free;
  continuous   the planner's rates, N_p proportional to sqrt(V_p / (C_p (I_p^2 + eps))) real-valued
               and unclamped: the best N for those rates (Cauchy-Schwarz), so never below planner;
  allocation   the same at rates 1 (what per-pixel N alone buys);
  optimal      the same at the rates minimising Var_T x C_T in every pixel (renderer.rates.
               optimal_rates on T, within the rate clamps, its strata step on T's image-wide
               share included; then r_1 searched again on a grid with the first split's
               children stratified on each pixel's own B, as the tracer draws them:
               Scorer.strata_rates): the allocation's total cost is
               (sum_p sqrt(w_p V_p C_p))^2 / tau, so no rates do better under the model (up to
               that search: the other levels' rates are the independent children's optimum). The plan's
               own rates differ where its integer N leaves slack (n_min, rounding up): there it
               re-optimises them to the cheapest at that N (renderer.rates.cheapest_rates), which
               on the low mountain is 96% of the pixels (128^2: planner 1.42, optimal 1.62);
  bound        the largest of these: the model's bound for any rates and N, optimistic by T's
               own noise (a plan is scored on the statistics it was made from);
  held out     the planner's plan and the optimal rates (with their real-valued N) made from T,
               scored under T', an independent pilot of the same size: no longer optimistic;
  swaps        (statistic_swaps) the planner fed a small pilot's statistics (the default pooling)
               scored under T', and the same with one statistic (V_0, V_i*, H_i*, p_i, t_i, I,
               B) replaced by T's: which estimate costs the small pilot's plan its efficiency;
  realized     the real jobs (default settings, both rounds: realized_gains) scored under T':
               the rates and N they gave their pixels, and their rates with the best N;
  pilot S      the plan made from an S-sample pilot (the default JobSettings pooling), median of
               --seeds pilots; "net" also charges the pilot's rays: uniform's rays at the plan's
               relMSE over (final + pilot) rays.
Pixels whose big pilot saw only zeros are taken as exactly zero in T (no rule-of-three prior).
"""
from __future__ import annotations

import argparse
import json
import statistics
from dataclasses import replace
from pathlib import Path

import numpy as np

from renderer.budget import Tolerance, plan
from renderer.geometry import compile_scene
from renderer.job import JobSettings, schedule
from renderer.local import render_to_tolerance
from renderer.pilot_rounds import exact_pilot, pilot_tasks
from renderer.pilot import LevelStats
from renderer.rates import RateSettings, optimal_rates
from renderer.scene import load_scene
from renderer.tasks import merge_results, run_tasks
from renderer.tracer import TraceSettings
from renderer.variance import cost, variance


def run_pilot(scene, W: int, H: int, job: JobSettings, seed: int, trace: TraceSettings):
    """(pilot SampleSums, Schedule) of one pilot of job.pilot_spp samples per pixel, W x H."""
    tasks = pilot_tasks(W, H, job)
    sums, tree = merge_results(W * H, tasks, run_tasks(scene, tasks, seed, trace),
                               levels=len(job.pilot_rates))
    return sums, schedule(sums, tree, W, H, job)


def widen(rates: np.ndarray, L: int) -> np.ndarray:
    """Rates (n, L') as (n, L): missing levels run at rate 1 (lumped), extra ones are dropped."""
    out = np.ones((rates.shape[0], L))
    k = min(L, rates.shape[1])
    out[:, :k] = rates[:, :k]
    return out


# r_1 values the strata's rate search tries (renderer.rates' clamps [0.05, 20]): every 0.05
# below 1 (roulette), every 0.25 above
STRATA_GRID = np.concatenate([np.arange(0.05, 1.0, 0.05), np.arange(1.0, 20.0 + 1e-9, 0.25)])


class Scorer:
    """relMSE and rays of a plan under the true statistics T (n pixels, L levels)."""

    def __init__(self, T: LevelStats, eps: float):
        self.T, self.eps = T, eps
        self.L = T.levels

    def __call__(self, rates: np.ndarray, N: np.ndarray) -> tuple[float, float]:
        T, r = self.T, widen(rates, self.L)
        v = variance(T.V0, T.Vs, T.Hs, T.p, r, T.B)
        return (float(np.mean(v / N / (T.I ** 2 + self.eps))),
                float(np.sum(N * cost(T.t, T.p, r))))

    def efficiency(self, rates, N) -> float:
        rel, rays = self(rates, N)
        return 1.0 / (rel * rays)

    def uniform(self) -> float:
        n = self.T.V0.size
        return self.efficiency(np.ones((n, self.L)), np.ones(n))

    def continuous_n(self, rates: np.ndarray) -> np.ndarray:
        """The best real-valued N (n,) at these rates: N_p proportional to sqrt(w_p / c_p), w the
        relMSE-weighted variance, c the cost in rays (any scale: the efficiency does not depend
        on it); a pixel with w = 0 gets ~no samples."""
        T, r = self.T, widen(rates, self.L)
        w = variance(T.V0, T.Vs, T.Hs, T.p, r, T.B) / (T.I ** 2 + self.eps)
        c = cost(T.t, T.p, r)
        return np.sqrt(w / np.maximum(c, 1e-300)) + 1e-300

    def continuous(self, rates: np.ndarray) -> float:
        """Efficiency at these rates with continuous_n."""
        return self.efficiency(rates, self.continuous_n(rates))

    def allocation_only(self) -> float:
        return self.continuous(np.ones((self.T.V0.size, self.L)))

    def strata_rates(self, rates: np.ndarray, grid: np.ndarray = STRATA_GRID) -> np.ndarray:
        """rates with r_1 re-searched per pixel on `grid` (and its own value kept where it is
        better) for the least Var[F] x C with the first split's children stratified
        (renderer.rates optimises for independent ones, of which the strata then lower the
        variance; the other levels' rates are kept)."""
        T, r = self.T, widen(rates, self.L).copy()
        best, best_r = variance(T.V0, T.Vs, T.Hs, T.p, r, T.B) * cost(T.t, T.p, r), r[:, 0].copy()
        for g in grid:
            r[:, 0] = g
            score = variance(T.V0, T.Vs, T.Hs, T.p, r, T.B) * cost(T.t, T.p, r)
            better = score < best
            best[better], best_r[better] = score[better], g
        r[:, 0] = best_r
        return r


TRUTH_SEED, HELD_OUT_SEED = 10_000, 20_000  # the big pilots' seeds: T and the independent T'


def big_pilot(scene, W: int, H: int, trace: TraceSettings, tol: Tolerance, truth_spp: int,
              seed: int = TRUTH_SEED) -> Scorer:
    """A Scorer under the statistics of one truth_spp-sample pilot (pixels whose pilot saw only
    zeros taken as exactly zero)."""
    big = JobSettings(tolerance=tol, **exact_pilot(truth_spp))
    _, sched = run_pilot(scene, W, H, big, seed, trace)
    T = replace(sched.stats, V0=np.where(sched.stats.all_zero, 0.0, sched.stats.V0))
    return Scorer(T, big.budget.relmse_eps)


def truth(scene, W: int, H: int, trace: TraceSettings, tol: Tolerance, truth_spp: int):
    """(Scorer under the "true" statistics T of a truth_spp-sample pilot, the plan made from T)."""
    score = big_pilot(scene, W, H, trace, tol, truth_spp)
    big = JobSettings(tolerance=tol, **exact_pilot(truth_spp))
    return score, plan(score.T, tol, big.rates, big.budget)


def model_study(scene, W: int, H: int, trace: TraceSettings, target: float, truth_spp: int):
    """(gains, the plan made from T, T's Scorer, T''s Scorer): model_gains' figures and what
    the report renders and swaps with."""
    tol = Tolerance(mode="image_relmse", value=target)
    score, best = truth(scene, W, H, trace, tol, truth_spp)
    held = big_pilot(scene, W, H, trace, tol, truth_spp, HELD_OUT_SEED)
    gains = {"truth_spp": truth_spp, "target": target, **_gains(score, best), **_held_out(score, held, best)}
    return gains, best, score, held


def model_gains(scene, W: int, H: int, trace: TraceSettings, target: float, truth_spp: int) -> dict:
    """The planner, continuous, allocation and bound gains in rays over uniform at equal image
    relMSE, and the held-out ones (module docstring)."""
    return model_study(scene, W, H, trace, target, truth_spp)[0]


def _held_out(score: Scorer, held: Scorer, best, rate_settings: RateSettings = RateSettings()) -> dict:
    """T's plan, and T's optimal rates with their real-valued N, scored under T'."""
    rates = score.strata_rates(optimal_rates(score.T, rate_settings))
    u = held.uniform()
    return {"held_out_planner_gain": round(held.efficiency(best.rates, best.N) / u, 3),
            "held_out_optimal_gain": round(held.efficiency(rates, score.continuous_n(rates)) / u, 3)}


SWAPPED = ("V0", "Vs", "Hs", "p", "t", "I", "B")


def statistic_swaps(scene, W: int, H: int, trace: TraceSettings, target: float, score: Scorer, held: Scorer,
                    pilot_spp: int = 4, seeds: int = 3) -> dict:
    """The planner fed a plain pilot_spp-sample pilot's statistics (default pooling, one round;
    4: JobSettings.pilot_spp; seeds pilots, medians), its efficiency gain over uniform under T'
    (held), alone ("pilot") and with each of SWAPPED taken from T instead (module docstring);
    "<name>_rates": the same plan's rates with the best real-valued N (Scorer.continuous), what
    a second round that sizes N from the final samples could make of them. Seeds whose pilot
    models a different number of levels than T are skipped."""
    tol = Tolerance(mode="image_relmse", value=target)
    job = JobSettings(tolerance=tol, **exact_pilot(pilot_spp))
    u = held.uniform()
    got: dict[str, list[float]] = {}
    for seed in range(seeds):
        _, sched = run_pilot(scene, W, H, job, 30_000 + seed, trace)
        S = sched.stats
        if S.levels != score.T.levels:
            continue
        for name in ("pilot",) + SWAPPED:
            stats = S if name == "pilot" else replace(S, **{name: getattr(score.T, name)})
            p = plan(stats, tol, job.rates, job.budget)
            got.setdefault(name, []).append(held.efficiency(p.rates, p.N) / u)
            got.setdefault(name + "_rates", []).append(held.continuous(p.rates) / u)
    return {"pilot_spp": pilot_spp, "seeds": len(got.get("pilot", [])),
            **{k: round(statistics.median(v), 3) for k, v in got.items()}}


REALIZED_SEED = 40_000  # the real jobs' seeds: REALIZED_SEED + k


def realized_gains(scene, W: int, H: int, trace: TraceSettings, target: float, held: Scorer,
                   seeds: int = 3) -> dict:
    """The real jobs (the default JobSettings, image_relmse at target: pilot, plan and both rounds,
    renderer.local.render_to_tolerance) scored under T' (held), medians of `seeds` jobs:
    "realized", the rates and N their pixels got; "realized_rates", their rates with the best
    real-valued N (Scorer.continuous); "realized_pilot_share", the pilot's share of their rays.
    Between the swaps' one-round plan and the headline's wall time: how much of the model's gain
    the jobs as run keep in rays, and whether their rates or their N lose the rest."""
    job = JobSettings(tolerance=Tolerance(mode="image_relmse", value=target))
    u = held.uniform()
    got: dict[str, list[float]] = {"realized": [], "realized_rates": [], "realized_pilot_share": []}
    for k in range(seeds):
        res = render_to_tolerance(scene, job, REALIZED_SEED + k, trace)
        N = res.out.samples.reshape(-1).astype(np.float64)
        rates = res.out.rates.reshape(N.size, -1)
        got["realized"].append(held.efficiency(rates, N) / u)
        got["realized_rates"].append(held.continuous(rates) / u)
        pilot_rays = float(res.pilot.rays.sum())
        got["realized_pilot_share"].append(pilot_rays / (pilot_rays + float(res.final.rays.sum())))
    return {"realized_seeds": seeds, **{k: round(statistics.median(v), 3) for k, v in got.items()}}


def _gains(score: Scorer, best, rate_settings: RateSettings = RateSettings()) -> dict:
    u = score.uniform()
    g = {"planner_gain": score.efficiency(best.rates, best.N) / u,
         "continuous_gain": score.continuous(best.rates) / u,
         "allocation_only_gain": score.allocation_only() / u,
         "optimal_rates_gain": score.continuous(score.strata_rates(optimal_rates(score.T, rate_settings))) / u}
    g = {k: round(v, 3) for k, v in g.items()}
    g["bound_gain"] = max(g.values())
    return {"levels": score.L, **g}


def study(doc: dict, size: int, truth_spp: int, pilots: list[int], target: float, seeds: int,
          nee: bool) -> dict:
    doc = json.loads(json.dumps(doc))
    doc["camera"]["width"] = doc["camera"]["height"] = size
    sd = load_scene(doc)
    scene = compile_scene(sd)
    trace = TraceSettings(max_depth=sd.max_depth, nee=nee)
    tol = Tolerance(mode="image_relmse", value=target)
    score, best = truth(scene, size, size, trace, tol, truth_spp)
    u = score.uniform()
    out = {"size": size, "truth_spp": truth_spp, "nee": nee, "target": target, **_gains(score, best),
           "pilots": {}}
    for spp in pilots:
        job = JobSettings(tolerance=tol, **exact_pilot(spp))
        gains, nets, cal, share = [], [], [], []
        for seed in range(seeds):
            sums, s = run_pilot(scene, size, size, job, seed, trace)
            rel, rays = score(s.plan.rates, s.plan.N)
            pilot_rays = float(sums.rays.sum())
            uniform_rays = 1.0 / (u * rel)  # uniform's rays to the same relMSE
            gains.append(uniform_rays / rays)
            nets.append(uniform_rays / (rays + pilot_rays))
            cal.append(rel / target)
            share.append(pilot_rays / (rays + pilot_rays))
        out["pilots"][spp] = {"gain": round(statistics.median(gains), 3),
                              "net_gain": round(statistics.median(nets), 3),
                              "relmse_over_target": round(statistics.median(cal), 2),
                              "pilot_share_of_rays": round(statistics.median(share), 3)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", type=Path, default=Path("examples/cornell.json"))
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--truth-spp", type=int, default=256)
    ap.add_argument("--pilot", type=int, action="append", default=None)
    ap.add_argument("--target", type=float, default=1e-3)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--no-nee", action="store_true")
    a = ap.parse_args()
    doc = json.loads(a.scene.read_text())
    res = study(doc, a.size, a.truth_spp, a.pilot or [6, 16], a.target, a.seeds, not a.no_nee)
    print(json.dumps({"scene": a.scene.stem, **res}, indent=1))


if __name__ == "__main__":
    main()
