"""The plan made from a big pilot's statistics, rendered: what rendering to a tolerance reaches in
wall time when the pilot's statistics are (nearly) exact and cost nothing.

Issue 6's goal 2 asks for a speed-up over uniform that the real jobs miss; the variance model's
figures (bench/efficiency_model.py) say what rates and N could give, in rays. This renders the
plan the default planner makes from a bench/efficiency_model big pilot (its N in one round, the
plan's rates, the renderer's final tasks) and measures its relMSE against the report's reference
and its wall time, so the method's ceiling is stated in the same units as the headline: uniform's
time to that relMSE (read off uniform's curve) over this time. The pilot and the scheduling are
not counted: the gap between this and a real job is what the small pilot and those stages cost.
"""
from __future__ import annotations

import statistics
import time

import numpy as np

from renderer.budget import Plan
from renderer.job import cut_tasks
from renderer.tasks import merge_rendered

from .curves import job_settings, time_to
from .scenes import Reference, relmse

SEED = 7000  # the renders' seeds: SEED + repeat


def plan_tasks(sc, p: Plan) -> list:
    """The renderer's final tasks for all of p's N in one round, at its rates."""
    W, H = sc.size
    return cut_tasks(p.N, np.zeros_like(p.N), p, W, H, job_settings(sc, p.mode, 1e-3))


def render_once(sc, ref: Reference, tasks: list, seed: int):
    """(wall seconds, relMSE against ref, the merged SampleSums) of one render of tasks."""
    W, H = sc.size
    t = time.perf_counter()
    sums, _ = merge_rendered(sc.compiled, tasks, seed, W * H, sc.trace)
    dt = time.perf_counter() - t
    return dt, relmse(sums.image().reshape(H, W, 3), ref), sums


def runs(sc, ref: Reference, best: Plan, repeats: int) -> dict:
    """`repeats` renders of best's N (one round) at its rates: their wall times (s), relMSEs
    against ref, their medians (t, e), the plan's predicted rays and the camera samples the
    last render holds."""
    tasks = plan_tasks(sc, best)
    times, errs = [], []
    for rep in range(repeats):
        dt, e, sums = render_once(sc, ref, tasks, SEED + rep)
        times.append(dt)
        errs.append(e)
    return {"times": times, "relmse": errs, "t": statistics.median(times), "e": statistics.median(errs),
            "rays": float(best.total_rays), "camera_samples": int(sums.count.sum())}


def gain(oracle: dict | None, uniform: list[dict]) -> tuple[float, float] | None:
    """(uniform's time to the oracle's relMSE on its curve, that over the oracle's time), or None
    when the curve does not reach it."""
    if not oracle or not oracle.get("e") or oracle["e"] <= 0:
        return None
    tu = time_to(uniform, oracle["e"])[0]
    return (tu, tu / oracle["t"]) if tu else None
