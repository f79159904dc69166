"""Rate and sample maps for docs/ (issue 3, item 6: the paper's figures 2 and 3).

    python bench/rate_maps.py [--size 128] [--pilot-spp 16] [--no-nee] SCENE [SCENE ...]

Runs the pilot and the scheduling stage only (the rates do not depend on the tolerance, and the
sample map only scales with it) and writes, per scene, docs/maps/<scene>_<nee|pt>/: pilot.png
(the pilot's image), samples.png (camera samples per pixel at pixel_relative 0.05, viridis, log
scale) and r1.png... (rates per level: red = splitting, blue = Russian roulette, white = 1),
plus stats.json with the medians the docs quote.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from renderer.budget import Tolerance
from renderer.geometry import compile_scene
from renderer.job import JobSettings, schedule
from renderer.pilot_rounds import pilot_tasks
from renderer.scene import load_scene
from renderer.tasks import merge_results, run_tasks
from renderer.tracer import TraceSettings
from service.images import count_map_png, png_bytes, rate_map_png

ROOT = Path(__file__).parents[1]


def maps(path: Path, size: int, pilot_spp: int, pilot_rates: tuple[int, ...], nee: bool, out: Path,
         all_levels: bool) -> dict:
    doc = json.loads(path.read_text())
    doc["camera"]["width"] = doc["camera"]["height"] = size
    scene = load_scene(doc)
    compiled = compile_scene(scene)
    job = JobSettings(tolerance=Tolerance(mode="pixel_relative", value=0.05), pilot_spp=pilot_spp,
                      pilot_rates=pilot_rates, model_levels=not all_levels)
    trace = TraceSettings(max_depth=scene.max_depth, nee=nee)
    tasks = pilot_tasks(size, size, job)
    sums, stats = merge_results(size * size, tasks, run_tasks(compiled, tasks, 1, trace),
                                levels=len(job.pilot_rates))
    sched = schedule(sums, stats, size, size, job)
    plan = sched.plan
    out.mkdir(parents=True, exist_ok=True)
    (out / "pilot.png").write_bytes(png_bytes(sums.image().reshape(size, size, 3)))
    (out / "samples.png").write_bytes(count_map_png(plan.N.reshape(size, size)))
    for i in range(plan.rates.shape[1]):
        (out / f"r{i + 1}.png").write_bytes(rate_map_png(plan.rates[:, i].reshape(size, size)))
    info = {"scene": path.stem, "size": size, "pilot_spp": pilot_spp, "nee": nee, "levels": sched.levels,
            "median_rates": [round(float(x), 3) for x in np.median(plan.rates, axis=0)],
            "median_N": float(np.median(plan.N))}
    (out / "stats.json").write_text(json.dumps(info, indent=1))
    return info


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenes", nargs="+", type=Path)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--pilot-spp", type=int, default=16)
    ap.add_argument("--pilot-rates", default="3,2,2", help="m_1,m_2,... (three levels for the maps)")
    ap.add_argument("--all-levels", action="store_true", help="model every pilot level (no choice of L)")
    ap.add_argument("--no-nee", action="store_true")
    a = ap.parse_args()
    for path in a.scenes:
        out = ROOT / "docs" / "maps" / f"{path.stem}_{'pt' if a.no_nee else 'nee'}"
        rates = tuple(int(x) for x in a.pilot_rates.split(","))
        print(json.dumps(maps(path, a.size, a.pilot_spp, rates, not a.no_nee, out, a.all_levels)))


if __name__ == "__main__":
    main()
