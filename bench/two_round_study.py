"""Study: does a two-round final stage, its second round allocated from the first's measured
variance, beat the pilot's allocation? (The "mix" variant is what the product now does, in
renderer/reallocate.py; this script keeps the comparison.)

    python bench/two_round_study.py [--scene cornell] [--size 64] [--target 1e-3] [--seeds 3]

Why ask: bench/efficiency_model.py splits the loss against the method's ceiling (Cornell 64^2,
1e-3, in rays): the pilot's rates with the exact N would give 1.31x uniform, the pilot's rates
with the pilot's N give 1.08x, so most of the loss is N, sized from a small pilot.

Variants, against the one-round product (`render_to_tolerance` with VerifySettings(share=1)):
  window  round 1 renders alpha N_p (at least min(N_p, 2)); each pixel's per-sample relMSE
          u_q = mean_c s_qc^2 / (I_qc^2 + eps) is measured; pixel p's estimate is the mean of u
          over its 3x3 neighbours WITHOUT p (so p's extra count is independent of p's samples);
          round 2 tops every pixel up to max(N1_p, lambda sqrt(u_p / C_p)).
  ratio   the same, but p's estimate is the pilot's prediction times the neighbours' measured /
          predicted ratio (keeps the pilot's per-pixel shape, corrects its level locally).
  mix     the geometric mean of the two (renderer.reallocate; "product" runs it in the renderer).
lambda for the pixels of one checkerboard colour is solved from the other colour's measured
terms alone, mean_q u_q / max(N1_q, lambda g_q) = target (each q's own u: an unbiased predictor
of its error, since N_q does not depend on it), so no pixel's count depends on its own samples.

Measured (session 6, pilot 4-8, efficiency = 1 / (relMSE x rays) per Mray, pilot included,
against a uniform render of the same size; 3-4 seeds), over the one-round product:
  cornell 64^2 1e-3: window +7%, ratio +6%, mix +11%;  cornell 96^2 1e-3: +6 / +5 / +8%
  radiosity_box 64^2 1e-3: +8 / -3 / +12%;  mountain_low 64^2 2e-4: -5 / +4 / +3%
  mountain_high 64^2 2e-4: -7 / -1 / -2%;  gap_room 32^2 2e-3 (32768-spp reference): -6 / +2 / 0%
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from renderer.budget import Tolerance
from renderer.geometry import compile_scene
from renderer.job import JobSettings, cut_tasks, schedule
from renderer.pilot_rounds import more_pilot, pilot_tasks
from renderer.local import render_to_tolerance
from renderer.reallocate import neighbour_mean, solve_lambda
from renderer.scene import load_scene
from renderer.tasks import longest_first, merge_results, run_tasks, uniform_tasks
from renderer.tracer import TraceSettings
from renderer.verify import VerifySettings

ROOT = Path(__file__).parents[1]
EPS = 1e-2  # relMSE epsilon, as BudgetSettings.relmse_eps


def two_round(scene, W, H, job, trace, seed, variant, alpha=0.5):
    """(image (n, 3), rays incl. the pilot's) of one two-round render."""
    n = W * H
    merged, rt = None, pilot_tasks(W, H, job)
    while rt:
        merged = merge_results(n, rt, run_tasks(scene, rt, seed, trace), levels=len(job.pilot_rates), into=merged)
        rt = more_pilot(merged[0], W, H, job)
    psums, pstats = merged
    sched = schedule(psums, pstats, W, H, job)
    p = sched.plan
    u01 = np.random.default_rng(1234).random(n)  # fixed: knows nothing of the samples
    N1 = np.where(p.N > 0, np.maximum(np.minimum(p.N, 2), np.floor(alpha * p.N + u01)), 0).astype(np.int64)
    t1 = cut_tasks(N1, np.zeros_like(N1), p, W, H, job)
    fs, _ = merge_results(n, t1, run_tasks(scene, t1, seed, trace, order=longest_first(t1, p.cost_sample)))
    I = (psums.sum_rgb + fs.sum_rgb) / np.maximum(psums.count + fs.count, 1)[:, None]
    ok = fs.count >= 2
    upred = p.var_sample / (sched.I ** 2 + EPS)
    u = np.where(ok, np.mean(fs.variance_rgb() / (I ** 2 + EPS), axis=1), upred)
    a, cnt = neighbour_mean(u, ok, W, H)
    window = np.where(cnt > 0, a, upred)
    b, _ = neighbour_mean(upred, ok, W, H)
    ratio = np.where((cnt > 0) & (b > 0), upred * a / np.maximum(b, 1e-300), upred)
    est = {"window": window, "ratio": ratio, "mix": np.sqrt(window * ratio)}[variant]
    g = np.sqrt(est / np.maximum(p.cost_sample, 1.0))
    colour = (np.arange(n) % W + np.arange(n) // W) % 2
    lam = np.array([solve_lambda(u[colour != c], N1[colour != c], g[colour != c], job.tolerance.value)
                    for c in (0, 1)])
    total = np.maximum(N1, np.floor(lam[colour] * g + u01[::-1])).astype(np.int64)
    extra = np.minimum(total - N1, np.maximum(4 * p.N - N1, 0))
    t2 = cut_tasks(extra, N1, p, W, H, job)
    merge_results(n, t2, run_tasks(scene, t2, seed, trace, order=longest_first(t2, p.cost_sample)), into=(fs, None))
    return fs.image(), int(fs.rays.sum() + psums.rays.sum())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", default="cornell")
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--target", type=float, default=1e-3)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--ref-spp", type=int, default=2048)
    a = ap.parse_args()
    raw = json.loads((ROOT / "examples" / f"{a.scene}.json").read_text())
    raw["camera"]["width"] = raw["camera"]["height"] = a.size
    doc = load_scene(raw)
    scene, trace, W = compile_scene(doc), TraceSettings(max_depth=doc.max_depth), a.size
    n = W * W
    cache = ROOT / "bench" / "out" / f"two_round_ref_{a.scene}_{a.size}_{a.ref_spp}.npz"
    if not cache.exists():
        t = uniform_tasks(W, W, a.ref_spp)
        s, _ = merge_results(n, t, run_tasks(scene, t, 999, trace))
        cache.parent.mkdir(parents=True, exist_ok=True)
        np.savez(cache, ref=s.image(), var=s.variance_rgb() / np.maximum(s.count, 1)[:, None])
    d = np.load(cache)
    ref, ref_var = d["ref"], d["var"]

    def relmse(img):
        return float(np.mean(((img.reshape(-1, 3) - ref) ** 2 - ref_var) / (ref ** 2 + EPS)))

    job = JobSettings(tolerance=Tolerance(mode="image_relmse", value=a.target))
    one = JobSettings(tolerance=job.tolerance, verify=VerifySettings(share=1.0))
    rows = {"one_round": [], "product": [], "window": [], "ratio": [], "mix": []}
    for seed in range(a.seeds):
        for k, j in (("one_round", one), ("product", job)):
            res = render_to_tolerance(scene, j, seed=seed, trace=trace)
            rows[k].append((relmse(res.out.image), int(res.final.rays.sum() + res.pilot.rays.sum())))
        for v in ("window", "ratio", "mix"):
            img, rays = two_round(scene, W, W, job, trace, seed, v)
            rows[v].append((relmse(img), rays))
    print(json.dumps({"scene": a.scene, "size": a.size, "target": a.target, "seeds": a.seeds, "variants": {
        k: {"efficiency_per_Mray": round(float(np.median([1e6 / (e * r) for e, r in v])), 2),
            "achieved_over_target": round(float(np.median([e for e, _ in v])) / a.target, 3)}
        for k, v in rows.items()}}, indent=1))


if __name__ == "__main__":
    main()
