"""Pictures of the three tolerance modes for README / docs/tolerance_modes.md.

    python bench/mode_pictures.py [--size 96] [--scene examples/cornell.json]

Renders the scene to one tolerance per mode (seed 1) and writes docs/modes/<mode>_image.png,
<mode>_samples.png (camera samples per pixel, viridis log scale, one shared scale) and
<mode>_error.png (predicted standard error relative to max(I, 0.1), one shared scale), plus
modes.json with each run's numbers.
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
from renderer.tracer import TraceSettings
from service.images import count_map_png, png_bytes

ROOT = Path(__file__).parents[1]
MODES = {"pixel_absolute": 0.02, "pixel_relative": 0.05, "image_relmse": 1e-3}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", type=Path, default=ROOT / "examples" / "cornell.json")
    ap.add_argument("--size", type=int, default=96)
    a = ap.parse_args()
    doc = json.loads(a.scene.read_text())
    doc["camera"]["width"] = doc["camera"]["height"] = a.size
    model = load_scene(doc)
    scene = compile_scene(model)
    out = ROOT / "docs" / "modes"
    out.mkdir(parents=True, exist_ok=True)
    runs = {}
    for mode, t in MODES.items():
        res = render_to_tolerance(scene, JobSettings(tolerance=Tolerance(mode=mode, value=t)), seed=1,
                                  trace=TraceSettings(max_depth=model.max_depth))
        runs[mode] = (t, res)
    n_all = np.concatenate([r.out.samples.ravel() for _, r in runs.values()])
    rel = {m: r.out.stderr_predicted / np.maximum(r.out.image.mean(axis=2), 0.1) for m, (_, r) in runs.items()}
    rel_all = np.concatenate([x.ravel() for x in rel.values()])
    info = {}
    for mode, (t, res) in runs.items():
        (out / f"{mode}_image.png").write_bytes(png_bytes(res.out.image))
        (out / f"{mode}_samples.png").write_bytes(count_map_png(res.out.samples, max(1, n_all.min()), n_all.max()))
        (out / f"{mode}_error.png").write_bytes(count_map_png(np.maximum(rel[mode], 1e-4), max(rel_all.min(), 1e-4),
                                                              rel_all.max()))
        info[mode] = {"tolerance": t, "camera_samples": int(res.out.samples.sum()),
                      "median_N": float(np.median(res.out.samples)), "max_N": int(res.out.samples.max()),
                      "predicted_error": res.summary["tolerance"]["predicted_error"],
                      "seconds": res.summary["times_s"]["total"]}
    (out / "modes.json").write_text(json.dumps(info, indent=1))
    print(json.dumps(info, indent=1))


if __name__ == "__main__":
    main()
