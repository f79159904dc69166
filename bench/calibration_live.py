"""The pixel modes' calibration over the pixels that have a variance to spend.

    python bench/calibration_live.py [--size 48] [--seeds 3] [SCENE ...]   (default: the mountains)

bench/calibration.py's q (mean over pixels of (error / target)^2) counts every pixel, and a pixel
whose one camera sample has next to no variance (sky: the camera ray misses, the radiance is
smooth across the pixel) has error ~0 at any plan; 36-39% of the mountains' pixels are sky, so
even a perfectly calibrated plan scores q ~ 0.62 there. This prints q over all pixels and over
the pixels whose uniform per-sample variance (the 4096-spp reference's spread times its spp) is
at least 1% of their target's variance, the ones a plan can bring to their target.
Session 5 at 48^2, 3 seeds: mountains q_all 0.47-0.55, q over those pixels 0.74-0.90 (62-64% of
the pixels); before N rounded up re-optimised its rates (renderer.budget) 0.41-0.51 and 0.65-0.84.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from calibration import ROOT, SWEEP, reference, score  # bench/, this script's folder
from renderer.budget import Tolerance
from renderer.geometry import compile_scene
from renderer.job import JobSettings
from renderer.local import render_to_tolerance
from renderer.scene import load_scene
from renderer.tracer import TraceSettings


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenes", nargs="*", type=Path,
                    default=[ROOT / "examples" / "mountain_low.json", ROOT / "examples" / "mountain_high.json"])
    ap.add_argument("--size", type=int, default=48)
    ap.add_argument("--ref-spp", type=int, default=4096)
    ap.add_argument("--seeds", type=int, default=3)
    a = ap.parse_args()
    for path in a.scenes:
        doc = json.loads(path.read_text())
        doc["camera"]["width"] = doc["camera"]["height"] = a.size
        model = load_scene(doc)
        scene, trace = compile_scene(model), TraceSettings(max_depth=model.max_depth)
        ref, ref_var = reference(scene, path.stem, a.size, a.ref_spp, trace)
        per_sample = ref_var * a.ref_spp
        for mode in ("pixel_absolute", "pixel_relative"):
            for t in SWEEP[mode]:
                job = JobSettings(tolerance=Tolerance(mode=mode, value=t))
                r = ref.mean(axis=1)
                target = t if mode == "pixel_absolute" else t * np.maximum(r, job.budget.relative_floor)
                live = per_sample >= 1e-2 * np.broadcast_to(target, r.shape) ** 2
                q_all, q_live = [], []
                for seed in range(a.seeds):
                    img = render_to_tolerance(scene, job, seed=seed, trace=trace).out.image.reshape(-1, 3)
                    q_all.append(score(mode, t, img, ref, ref_var, job))
                    q_live.append(score(mode, t, img, ref, ref_var, job, live))
                print(json.dumps({"scene": path.stem, "mode": mode, "tolerance": t,
                                  "q_all": round(float(np.mean(q_all)), 3),
                                  "q_with_variance": round(float(np.mean(q_live)), 3),
                                  "share_with_variance": round(float(live.mean()), 3)}), flush=True)


if __name__ == "__main__":
    main()
