"""Where a pixel mode's calibration goes: predicted against measured Var[F], per class of pixel.

    python bench/prediction_terms.py [--size 32] [--mode pixel_absolute] [--tol 0.05] [SCENE ...]

For each scene: the plan of a normal job (the default 4-sample pilot), then
  - the measured variance of one camera sample at the plan's rates (--spp independent samples);
  - a "truth" for the model's inputs: a --truth-spp pilot with no pooling, shrinkage or floors;
and per class of pixel (by the truth's p_1: sky < 0.05 <= partial < 0.95 <= surface; surface
split by N = 1 / N > 1) it prints the class's share, the achieved Var / (N tau) (mean), the
predicted over measured variance (ratio of sums) with the plan's inputs and with the truth's,
and the same with one input at a time swapped for the truth's (which estimate is off), then
E[measured / predicted], which is what the Jensen factor (last column) stands for. Last, the
formula itself at fixed roulette rates r_1 = 1 ... 0.05 on the surface pixels, truth inputs.

What it showed (session 5, mountains 32^2-48^2): the formula holds at every roulette rate
(truth / measured 1.000-1.008); the 1.8x over-statement at N = 1 is the sky's (37-39% of the
pixels, their prediction pooled from the mountain beside them, their error ~0 whatever the
plan); surface pixels at N = 1 are predicted to 0.95-1.03 and deliver 1 / Jensen factor.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from renderer.budget import Tolerance, jensen_factor
from renderer.geometry import compile_scene
from renderer.job import JobSettings, schedule
from renderer.pilot_rounds import exact_pilot, pilot_tasks
from renderer.pilot import PilotSettings, level_stats
from renderer.scene import load_scene
from renderer.tasks import merge_results, run_tasks
from renderer.tracer import TraceSettings, render_task
from renderer.variance import variance

ROOT = Path(__file__).parents[1]
RAW = PilotSettings(window=1, camera_window=1, prior_samples=0, camera_prior_samples=0,
                    image_samples=0, relative_floor=0.0)


def pilot_stats(scene, W, H, job, trace, seed, settings=None):
    tasks = pilot_tasks(W, H, job)
    sums, pil = merge_results(W * H, tasks, run_tasks(scene, tasks, seed, trace), levels=len(job.pilot_rates))
    if settings is None:
        return schedule(sums, pil, W, H, job)
    return level_stats(sums, pil, np.asarray(job.pilot_rates, float), W, H, np.arange(W * H), settings)


def measured(scene, rates, spp, seed, trace):
    n = rates.shape[0]
    px = np.arange(n, dtype=np.int64)
    res = render_task(scene, px, np.zeros(n, np.int64), np.full(n, spp, np.int64), rates, seed,
                      settings=trace)
    return res.sums.variance()


def predict(s, r):
    return variance(s.V0, s.Vs, s.Hs, s.p, r, s.B)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenes", nargs="*", type=Path,
                    default=[ROOT / "examples" / "mountain_low.json", ROOT / "examples" / "mountain_high.json"])
    ap.add_argument("--size", type=int, default=32)
    ap.add_argument("--mode", default="pixel_absolute", choices=["pixel_absolute", "pixel_relative"])
    ap.add_argument("--tol", type=float, default=0.05)
    ap.add_argument("--spp", type=int, default=256, help="samples measuring Var[F] per pixel")
    ap.add_argument("--truth-spp", type=int, default=256, help="pilot samples of the truth")
    a = ap.parse_args()
    for path in a.scenes:
        doc = json.loads(path.read_text())
        doc["camera"]["width"] = doc["camera"]["height"] = a.size
        model = load_scene(doc)
        scene, trace, W = compile_scene(model), TraceSettings(max_depth=model.max_depth), a.size
        # per-pixel statistics: the plain pilot (no sparse round's blocks)
        job = JobSettings(tolerance=Tolerance(mode=a.mode, value=a.tol), sparse_pilot=False)
        sched = pilot_stats(scene, W, W, job, trace, 0)
        pl, est, L = sched.plan, sched.stats, sched.levels
        big = JobSettings(tolerance=job.tolerance, **exact_pilot(a.truth_spp))
        tru = pilot_stats(scene, W, W, big, trace, 77, RAW).lumped(L)
        vm = measured(scene, pl.rates, a.spp, 99, trace)
        vp, vt, jf = predict(est, pl.rates), predict(tru, pl.rates), jensen_factor(est)
        p1 = tru.p[:, 0]
        surf = p1 >= 0.95
        print(f"== {path.stem} {W}^2 {a.mode} {a.tol}: L = {L}, median rates at N = 1 "
              f"{np.median(pl.rates[pl.N == 1], axis=0).round(3).tolist()}")
        print("class          share  Var/(N tau)  pred/meas  truth/meas  swap V0 Vs Hs p       "
              "E[meas/pred]  jensen")
        for name, k in [("sky", p1 < 0.05), ("partial", (p1 >= 0.05) & ~surf),
                        ("surface N=1", surf & (pl.N == 1)), ("surface N>1", surf & (pl.N > 1))]:
            if not k.any():
                continue
            swaps = []
            for key in ("V0", "Vs", "Hs", "p"):
                mix = {f: getattr(est, f) for f in ("V0", "Vs", "Hs", "p", "B")}
                mix[key] = getattr(tru, key)
                swaps.append(variance(mix["V0"], mix["Vs"], mix["Hs"], mix["p"], pl.rates, mix["B"])[k].sum()
                             / vm[k].sum())
            live = k & (vp > 0)
            print(f"{name:13s} {k.mean():6.3f}  {np.mean(vm[k] / pl.N[k] / pl.tau[k]):11.3f}  "
                  f"{vp[k].sum() / vm[k].sum():9.3f}  {vt[k].sum() / vm[k].sum():10.3f}  "
                  + " ".join(f"{s:.3f}" for s in swaps)
                  + f"  {np.mean(vm[live] / vp[live]):12.3f}  {jf[k].mean():6.3f}")
        print("fixed r_1 on surface pixels:  r_1  truth/meas  pred/meas")
        for q in (1.0, 0.4, 0.05):
            r = np.full_like(pl.rates, 1.0)
            r[:, 0] = q
            vq = measured(scene, r, a.spp, 5, trace)
            print(f"{'':30s}{q:5.2f}  {predict(tru, r)[surf].sum() / vq[surf].sum():10.3f}  "
                  f"{predict(est, r)[surf].sum() / vq[surf].sum():9.3f}")


if __name__ == "__main__":
    main()
