"""A V_0 estimator that is not a difference: camera-sample twins sharing their later random numbers.

    python -m bench.v0_twins [--scene mountain_low --scene cornell ...] [--pairs 2] [--window 3]
                             [--target 1e-3] [--repeats 7] [--scale 0.5]

A study, not a feature (the tracer has no twin samples yet). Why: the report's statistic swaps
(bench/efficiency_model.statistic_swaps) find V_0, the camera level's variance, to be the small
pilot's estimate that costs its plan most. The pilot's V_0 = S_0 - p_1 S_1 / m_1 is a small
difference of two noisy moments (on the low mountain the big pilot's V_0 is a median 12% of its
S_0, and most of that is renderer.pilot's relative floor, 0.1 S_0).

A twin of camera sample (p, j) takes its position in the pixel from another sample index but
keeps the key of (p, j), so every later random number (directions, light samples, roulette) is
the original's: D = (f(x, u) - f(x', u))^2 / 2 has expectation E_u[Var_x f(x, u)] >= V_0 = Var_x
E_u[f(x, u)] (Jensen), with equality where f varies with x only through its mean: on a smooth
surface the twin's path runs beside the original's and D is ~0, across an edge it is the edge's
variance. Here the twins are pairs of uniform samples (rates 1) of every pixel, apart from the
pilot.

Per scene (bench/report's, at --scale of its size), one round at image_relmse --target, the plans
the planner makes from a plain 4-sample pilot's statistics (default pooling): as they are; with
V_0 replaced by D (--pairs twin pairs a pixel, averaged over --window x --window pixels); by
max(D, the pilot's relative floor on V_0); by the 256-sample pilot's V_0 (bench/efficiency_model's
T: what a better V_0 alone buys, in real renders rather than the model's swap); and the plan from
that 256-sample pilot itself (the oracle, the report's goal-2 line). Each is rendered --repeats
times, interleaved, against the report's reference: median time x mean relMSE and rays x relMSE
(lower is better), with the pairs' own rays beside them, and D over the 256-sample pilot's V_0
(quantiles).

The twins are rendered by the Python level loop (renderer.tracer._trace_chunk, on the embreex
backend) with renderer.tracer.camera_rays swapped for `twin_rays` while they render; nothing
else in the renderer changes.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import statistics
from dataclasses import replace

import numpy as np

from bench.efficiency_model import run_pilot, truth
from bench.report import oracle as oracle_run
from bench.report import scenes
from bench.report.curves import warm
from bench.report.mitsuba_adapter import MitsubaAdapter
from bench.report.run import Config
from renderer import tracer
from renderer.accel import Accel
from renderer.budget import Tolerance, plan
from renderer.job import JobSettings
from renderer.pilot_rounds import exact_pilot
from renderer.pooling import BoxSums
from renderer.tracer import STREAM_PILOT, render_task

TWIN_OFFSET = 1 << 40  # a twin's position is that of sample index j + TWIN_OFFSET of its pixel
PAIRS_SEED, PILOT_SEED, RENDER_SEED = 41, 30_000, 800


def twin_rays(offset: int):
    """A camera_rays for renderer.tracer that writes, over each ray's origin and direction, those
    of sample index + offset of the same pixel and keeps the ray's own key."""
    original = tracer.camera_rays

    def rays(cam, seed, stream, pixels, samples, out=None, counts=None):
        o = original(cam, seed, stream, pixels, samples, out, counts)
        m = int(np.sum(counts)) if counts is not None else pixels.shape[0]
        moved = original(cam, seed, stream, pixels, np.asarray(samples, np.int64) + offset, None, counts)
        o[0][:m], o[1][:m] = moved[0][:m], moved[1][:m]
        return o
    return rays


@contextlib.contextmanager
def twins(offset: int = TWIN_OFFSET):
    """renderer.tracer.camera_rays is twin_rays(offset) inside the block."""
    original = tracer.camera_rays
    tracer.camera_rays = twin_rays(offset)
    try:
        yield
    finally:
        tracer.camera_rays = original


def twin_differences(sc, pairs: int, seed: int = PAIRS_SEED, offset: int = TWIN_OFFSET) -> tuple[np.ndarray, float]:
    """(D (n, pairs): (f - f_twin)^2 / 2 of samples 0 .. pairs - 1 of every pixel, f the scalar
    mean(RGB) estimate at rates 1; the pairs' rays). Each sample is its own slot (a pixel repeated
    `pairs` times, one sample each), so the task's sums are the samples themselves."""
    W, H = sc.size
    n = W * H
    accel = Accel(sc.compiled.vertices_f32, "embreex")  # the Python level loop, whose camera_rays twins swap
    pix = np.repeat(np.arange(n, dtype=np.int64), pairs)
    smp = np.tile(np.arange(pairs, dtype=np.int64), n)
    one = np.ones(pix.size, np.int64)
    out, rays = [], 0.0
    for twin in (False, True):
        with twins(offset) if twin else contextlib.nullcontext():
            r = render_task(sc.compiled, pix, smp, one, None, seed, STREAM_PILOT, sc.trace, False, accel)
        out.append(r.sums.sum_rgb.mean(axis=1))
        rays += float(r.sums.rays.sum())
    return ((out[0] - out[1]) ** 2 / 2).reshape(n, pairs), rays


def windowed(x: np.ndarray, W: int, H: int, window: int) -> np.ndarray:
    """Mean of x (n,) over the window x window pixels around each pixel (clipped at the edges)."""
    if window <= 1:
        return x
    box = BoxSums(np.arange(W * H, dtype=np.int64), W, H)
    return box(x, window) / box(np.ones(W * H), window)


def study(name: str, scale: float, pairs: int, window: int, target: float, repeats: int) -> dict:
    sc = scenes.load(name, scale)
    warm(sc)
    W, H = sc.size
    tol = Tolerance(mode="image_relmse", value=target)
    score, oracle = truth(sc.compiled, W, H, sc.trace, tol, 256)
    job = JobSettings(tolerance=tol, **exact_pilot(4))
    pilot_sums, sched = run_pilot(sc.compiled, W, H, job, PILOT_SEED, sc.trace)
    D, pair_rays = twin_differences(sc, pairs)
    D_V0 = windowed(D.mean(axis=1), W, H, window)
    S = sched.stats
    # the pilot's relative floor on V_0 (renderer.pilot: 0.1 of S_0; S_0 ~ V_0 + p_1 S_1 / m_1 where unfloored)
    floor = job.pooling.relative_floor * (S.V0 + S.p[:, 0] * S.Vs[:, 0] / job.pilot_rates[0]) if S.levels else 0.0
    plans = {"pilot": plan(S, tol, job.rates, job.budget),
             "pilot, V_0 = D": plan(replace(S, V0=D_V0), tol, job.rates, job.budget),
             "pilot, V_0 = max(D, floor)": plan(replace(S, V0=np.maximum(D_V0, floor)), tol, job.rates, job.budget),
             "pilot, V_0 = big pilot's": plan(replace(S, V0=score.T.V0), tol, job.rates, job.budget),
             "oracle": oracle}
    ref, _ = scenes.references(sc, MitsubaAdapter(), Config(mode="full", scale=scale, repeats=3), False, None)
    tasks = {k: oracle_run.plan_tasks(sc, p) for k, p in plans.items()}
    runs: dict[str, list] = {k: [] for k in plans}
    for rep in range(repeats):
        for k in plans:
            dt, e, sums = oracle_run.render_once(sc, ref, tasks[k], RENDER_SEED + rep)
            runs[k].append((dt, e, float(sums.rays.sum())))
    out = {"scene": name, "size": [W, H], "pairs": pairs, "window": window, "target": target, "repeats": repeats,
           "pair_rays": pair_rays, "pilot_rays": float(pilot_sums.rays.sum()),
           "D_over_V0_quantiles_10_25_50_75_90": [round(float(q), 3) for q in np.quantile(
               (D.mean(axis=1) + 1e-12) / (score.T.V0 + 1e-12), [0.1, 0.25, 0.5, 0.75, 0.9])]}
    for k, v in runs.items():
        e = statistics.mean(x[1] for x in v)
        out[k] = {"time_s": round(statistics.median(x[0] for x in v), 5), "relmse": float(f"{e:.4g}"),
                  "time_x_relmse_us": round(statistics.median(x[0] for x in v) * e * 1e6, 3),
                  "rays_x_relmse": round(statistics.median(x[2] for x in v) * e, 2)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", action="append", default=None)
    ap.add_argument("--pairs", type=int, default=2)
    ap.add_argument("--window", type=int, default=3)
    ap.add_argument("--target", type=float, default=1e-3)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--scale", type=float, default=0.5)
    a = ap.parse_args()
    for name in a.scene or ["mountain_low", "mountain_high", "cornell"]:
        print(json.dumps(study(name, a.scale, a.pairs, a.window, a.target, a.repeats)), flush=True)


if __name__ == "__main__":
    main()
