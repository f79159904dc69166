"""Predicted against measured variance of one camera sample per pixel (issue 3, item 2), by pilot.

    python -m bench.variance_by_pilot [SCENE] [TOLERANCE] [--seeds 3]

For one scene of the report (at its size there) and an image_relmse tolerance, each pilot below
plans a job; at the plan's rates 256 fresh camera samples per pixel measure the variance the plan
predicted. Printed per seed, over the pixels the plan sized (N above n_min): the median of
measured / predicted, the ratio of sums, and the verification round's measured over predicted
image error (renderer.verify; above 1: a top-up). The pilots: the default (on an image of at
least 64 px a side, the sparse round: two samples per 2 x 2 block, planned on the blocks), two
samples in every pixel, sixteen in every pixel.
"""
from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np

from bench.report import scenes
from bench.report.calibration import measured_variance
from bench.report.curves import job_settings, warm
from renderer import local
from renderer.budget import BudgetSettings

PILOTS = {
    "default": {},
    "2 in every pixel": {"sparse_pilot": False},
    "16 in every pixel": {"sparse_pilot": False, "pilot_spp": 16, "two_round_start_spp": 16},
}
MEASURE_SPP = 256


def one(scene, job, seed: int) -> tuple[float, float, float | None]:
    """(median measured / predicted, ratio of sums, image error measured / predicted) of one job."""
    res = local.render_to_tolerance(scene.compiled, job, seed=5000 + seed, trace=scene.trace)
    plan = res.schedule.plan
    meas = measured_variance(scene, plan.rates, MEASURE_SPP, 4711 + seed)
    pred = plan.var_sample
    sized = (meas > 0) & (pred > 0) & (plan.N > BudgetSettings().n_min)
    return (float(np.median(meas[sized] / pred[sized])), float(meas[sized].sum() / pred[sized].sum()),
            res.summary.get("verify", {}).get("measured_over_predicted"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scene", nargs="?", default="mountain_high")
    ap.add_argument("tolerance", nargs="?", type=float, default=1e-3)
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args()
    scene = scenes.load(args.scene, 0.5)
    warm(scene)
    print(f"{args.scene} {scene.size[0]}x{scene.size[1]}, image_relmse {args.tolerance}, "
          f"{MEASURE_SPP} samples per pixel measured")
    for name, change in PILOTS.items():
        job = replace(job_settings(scene, "image_relmse", args.tolerance), **change)
        rows = [one(scene, job, seed) for seed in range(args.seeds)]
        print(f"  {name:18s} " + "; ".join(f"median {m:.2f}, sums {s:.2f}, image {'-' if v is None else f'{v:.2f}'}"
                                           for m, s, v in rows))


if __name__ == "__main__":
    main()
