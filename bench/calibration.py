"""Is the tolerance honoured? Requested against achieved error, per scene, mode and tolerance.

    python bench/calibration.py [--size 64] [--ref-spp 4096] [--seeds 2] [SCENE ...]

Each scene is rendered at --size^2 to a sweep of tolerances in each mode and measured against a
uniform render of --ref-spp samples (cached in bench/out/, its own noise subtracted):
  pixel_absolute / pixel_relative: q = mean over pixels of (error / target)^2, the scalar
    mean(RGB) (the pixel modes promise a standard error, so q = 1 is perfect);
  image_relmse: achieved relMSE (mean over pixels and channels) / requested.
For the pixel modes q is also given over the pixels whose N the plan sized ("sized": N > n_min):
a pixel held at n_min already has less variance than its target (hard cases 3 and 4; a sky pixel
has none at all), so it pulls the all-pixel mean below 1 without anything being mis-predicted;
and over the pixels with a variance to spend ("with_variance": the reference's per-sample
variance at least 1% of the target's): 36-39% of the mountains' pixels are sky, error ~0 at any
plan, so even a perfect plan scores q ~ 0.62 over all their pixels.
"from_spread": the same figures from the seeds' spread alone (per pixel, the variance of the
seeds' values over the target), blind to the reference's own noise, which is near the target
where the reference is dark or noisy (gap_room at 1e-3, the radiosity box's light).
References are cached in bench/out/ under a hash of renderer/'s sources, so a renderer change
(such as session 3's NEE fix, which brightened gap_room 3.9%) never meets a stale reference.
Target band (issue 3): q in [0.7, 1.3]; relMSE ratio in [0.7, 1.3] (within 30%).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from renderer.budget import Tolerance
from renderer.geometry import compile_scene
from renderer.job import JobSettings
from renderer.local import render_to_tolerance
from renderer.scene import load_scene
from renderer.tasks import merge_results, run_tasks, uniform_tasks
from renderer.tracer import TraceSettings
from renderer.verify import VerifySettings
from source_hash import renderer_hash  # bench/, this script's folder
from tolerance_scores import pixel_q, pixel_q_from_spread, pixel_target

ROOT = Path(__file__).parents[1]
SWEEP = {"pixel_absolute": (0.1, 0.05), "pixel_relative": (0.1, 0.05), "image_relmse": (4e-3, 1e-3)}


def reference(scene, name: str, size: int, spp: int, trace: TraceSettings):
    """(ref (n, 3), var of the ref's scalar mean (n,)), cached per renderer version."""
    cache = ROOT / "bench" / "out" / f"calib_{name}_{size}_{spp}_{renderer_hash()}.npz"
    if cache.exists():
        d = np.load(cache)
        return d["ref"], d["var"]
    n = size * size
    tasks = uniform_tasks(size, size, spp)
    sums, _ = merge_results(n, tasks, run_tasks(scene, tasks, 4242, trace))
    ref, var = sums.image(), sums.variance() / np.maximum(sums.count, 1)
    cache.parent.mkdir(parents=True, exist_ok=True)
    np.savez(cache, ref=ref, var=var)
    return ref, var


def score(mode: str, t: float, img, ref, ref_var, job: JobSettings, sized=None) -> float:
    """Achieved over requested error (module docstring); `sized` (n,) bool restricts the pixel
    modes' mean to those pixels."""
    if mode == "image_relmse":
        err = (img - ref) ** 2 - ref_var[:, None]
        return float(np.mean(err / (ref ** 2 + job.budget.relmse_eps))) / t
    return pixel_q(mode, t, img.mean(axis=1), ref.mean(axis=1), ref_var, job.budget.relative_floor, sized)


def with_variance(mode: str, t: float, ref, per_sample_var, job: JobSettings) -> np.ndarray:
    """(n,) bool: pixels whose one camera sample's variance (the reference's, uniform) is at
    least 1% of their target's: the ones a plan can bring to their target."""
    return per_sample_var >= 1e-2 * pixel_target(mode, t, ref.mean(axis=1), job.budget.relative_floor) ** 2


def from_spread(mode: str, t: float, images: list, ref, job: JobSettings) -> float:
    """Achieved over requested from the seeds' spread (variance across seeds, ddof 1)."""
    x = np.asarray(images)
    if mode == "image_relmse":
        return float(np.mean(np.var(x, axis=0, ddof=1) / (ref ** 2 + job.budget.relmse_eps))) / t
    return pixel_q_from_spread(mode, t, x.mean(axis=2), ref.mean(axis=1), job.budget.relative_floor)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenes", nargs="*", type=Path, default=sorted((ROOT / "examples").glob("*.json")))
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--ref-spp", type=int, default=4096)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--modes", nargs="+", choices=list(SWEEP), default=list(SWEEP))
    ap.add_argument("--no-verify", action="store_true", help="skip the verification round (renderer.verify)")
    a = ap.parse_args()
    rows = []
    for path in a.scenes:
        doc = json.loads(path.read_text())
        doc["camera"]["width"] = doc["camera"]["height"] = a.size
        model = load_scene(doc)
        scene = compile_scene(model)
        trace = TraceSettings(max_depth=model.max_depth)
        ref, ref_var = reference(scene, path.stem, a.size, a.ref_spp, trace)
        for mode in a.modes:
            for t in SWEEP[mode]:
                job = JobSettings(tolerance=Tolerance(mode=mode, value=t),
                                  verify=VerifySettings(enabled=not a.no_verify))
                got, sized, factors, images = [], [], [], []
                for seed in range(a.seeds):
                    res = render_to_tolerance(scene, job, seed=seed, trace=trace)
                    img = res.out.image.reshape(-1, 3)
                    mask = res.schedule.plan.N > job.budget.n_min
                    got.append(score(mode, t, img, ref, ref_var, job))
                    sized.append(score(mode, t, img, ref, ref_var, job, mask))
                    factors.append(res.verdict.factor)
                    images.append(img)
                row = {"scene": path.stem, "mode": mode, "tolerance": t, "achieved_over_requested":
                       round(float(np.mean(got)), 3), "per_seed": [round(g, 3) for g in got],
                       "verify_factor": [None if not np.isfinite(f) else round(f, 3) for f in factors]}
                if len(images) > 1:
                    row["from_spread"] = round(from_spread(mode, t, images, ref, job), 3)
                if mode != "image_relmse":
                    live = with_variance(mode, t, ref, ref_var * a.ref_spp, job)
                    row["sized_pixels"] = round(float(np.mean(sized)), 3)
                    row["sized_share"] = round(float(np.mean(mask)), 3)
                    row["with_variance"] = round(float(np.mean([score(mode, t, im, ref, ref_var, job, live)
                                                               for im in images])), 3)
                    row["with_variance_share"] = round(float(live.mean()), 3)
                rows.append(row)
                print(json.dumps(row), flush=True)
    inside = [0.7 <= r["achieved_over_requested"] <= 1.3 for r in rows]
    print(json.dumps({"runs": len(rows), "inside_[0.7,1.3]": int(sum(inside)),
                      "median": float(np.median([r["achieved_over_requested"] for r in rows])),
                      "reference": f"tolfarm uniform {a.ref_spp} spp at {a.size}^2"}))


if __name__ == "__main__":
    main()
