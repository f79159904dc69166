"""What stratified split children buy at one plan: variance at equal rays, and their time.

    python -m bench.strata_gain [--scene cornell --scene mountain_low ...] [--tolerance 3e-3]
                                   [--seeds 12] [--scale 0.5]

For each scene (bench/report's, at --scale of its size) one image_relmse job at --tolerance is
planned (seed 0) and its first-round final tasks are kept. They are rendered --seeds times with
the first split's children in strata (renderer.strata, the default) and --seeds times with them
independent (TraceSettings.split_strata=False), alternating, each seed the same for both. Per
pixel the variance of the image over the seeds, weighted as image_relmse weights it (1 / (I^2 +
eps)); "gain" is the independent children's mean weighted variance over the strata's, at the
same rays (the rays differ only by the stochastic rounding's draws), and "time" the strata's
median render time over the independent children's (same tasks, interleaved).
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from dataclasses import replace

import numpy as np

from bench.report import scenes
from bench.report.curves import job_settings, warm
from renderer.budget import BudgetSettings
from renderer.local import render_to_tolerance
from renderer.tasks import merge_rendered

SCENES = ("cornell", "mountain_low", "mountain_high", "radiosity_box")
EPS = BudgetSettings().relmse_eps  # image_relmse's weights 1 / (I^2 + eps)


def first_round_tasks(sc, tolerance: float) -> list:
    """The final tasks one job at `tolerance` plans (seed 0): its first round."""
    job = job_settings(sc, "image_relmse", tolerance)
    kept = {}
    render_to_tolerance(sc.compiled, job, seed=0, trace=sc.trace,
                        on_schedule=lambda sched, tasks: kept.update(tasks=tasks))
    return kept["tasks"]


def measure(name: str, tolerance: float, seeds: int, scale: float) -> dict:
    sc = scenes.load(name, scale)
    warm(sc)
    W, H = sc.size
    tasks = first_round_tasks(sc, tolerance)
    traces = {"strata": sc.trace, "independent": replace(sc.trace, split_strata=False)}
    images = {k: [] for k in traces}
    times = {k: [] for k in traces}
    rays = {k: [] for k in traces}
    for s in range(seeds):
        for k, trace in traces.items():
            t0 = time.perf_counter()
            sums = merge_rendered(sc.compiled, tasks, 1000 + s, W * H, trace)[0]
            times[k].append(time.perf_counter() - t0)
            images[k].append(sums.image().mean(axis=1))
            rays[k].append(float(sums.rays.sum()))
    weighted = {}
    for k, imgs in images.items():
        a = np.array(imgs)
        weighted[k] = float(np.mean(a.var(axis=0, ddof=1) / (a.mean(axis=0) ** 2 + EPS)))
    return {"scene": name, "size": [W, H], "tolerance": tolerance, "seeds": seeds, "tasks": len(tasks),
            "gain": round(weighted["independent"] / weighted["strata"], 3),
            "rays_ratio": round(statistics.mean(rays["strata"]) / statistics.mean(rays["independent"]), 4),
            "time_ratio": round(statistics.median(times["strata"]) / statistics.median(times["independent"]), 3),
            "median_s": {k: round(statistics.median(v), 4) for k, v in times.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", action="append", choices=SCENES)
    ap.add_argument("--tolerance", type=float, default=3e-3)
    ap.add_argument("--seeds", type=int, default=12)
    ap.add_argument("--scale", type=float, default=0.5)
    a = ap.parse_args()
    if a.seeds < 3:
        ap.error("--seeds must be at least 3 (a variance over the seeds)")
    for name in a.scene or SCENES:
        print(json.dumps(measure(name, a.tolerance, a.seeds, a.scale)), flush=True)


if __name__ == "__main__":
    main()
