"""Speed of the path tracer against raw embreex on the same rays, and first-call costs.

    python bench/tracer_speed.py [--scene examples/cornell.json] [--spp 16] [--repeats 3]

Renders the scene uniformly on one thread with an instrumented Accel that times every Embree call,
so the ratio "full tracer rays/s / Embree-only rays/s" compares the same rays in the same run
(the limit: a tracer with free shading). Then the same render on all cores. Medians of --repeats.
Also reports the first call (numba compilation or cache load, Embree build) and peak RSS.
"""
from __future__ import annotations

import argparse
import json
import resource
import statistics
import time
from pathlib import Path

import numpy as np

t_import = time.perf_counter()
from renderer.accel import Accel  # noqa: E402
from renderer.geometry import compile_scene  # noqa: E402
from renderer.scene import load_scene  # noqa: E402
from renderer.tasks import default_threads, merge_results, run_tasks, uniform_tasks  # noqa: E402
from renderer.tracer import TraceSettings, render_task  # noqa: E402


class TimedAccel(Accel):
    def __init__(self, v):
        super().__init__(v)
        self.seconds = 0.0
        self.rays = 0

    def intersect(self, o, d):
        t = time.perf_counter()
        r = super().intersect(o, d)
        self.seconds += time.perf_counter() - t
        self.rays += o.shape[0]
        return r

    def occluded(self, o, d, tmax):
        t = time.perf_counter()
        r = super().occluded(o, d, tmax)
        self.seconds += time.perf_counter() - t
        self.rays += o.shape[0]
        return r


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="examples/cornell.json")
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    scene_doc = load_scene(Path(a.scene))
    scene = compile_scene(scene_doc)
    W, H = scene.camera.width, scene.camera.height
    settings = TraceSettings(max_depth=scene_doc.max_depth)
    t0 = time.perf_counter()
    render_task(scene, np.arange(64, dtype=np.int64), np.zeros(64, np.int64), np.ones(64, np.int64), None, 0,
                settings=settings)
    first_call = time.perf_counter() - t0
    px = np.arange(W * H, dtype=np.int64)
    ratios, single, multi = [], [], []
    for rep in range(a.repeats):
        acc = TimedAccel(scene.vertices_f32)
        t = time.perf_counter()
        res = render_task(scene, px, np.zeros(W * H, np.int64), np.full(W * H, a.spp, np.int64), None, rep,
                          settings=settings, accel=acc)
        dt = time.perf_counter() - t
        rays = int(res.sums.rays.sum())
        assert rays == acc.rays
        single.append(rays / dt)
        ratios.append((rays / dt) / (acc.rays / acc.seconds))
        tasks = uniform_tasks(W, H, a.spp)
        t = time.perf_counter()
        sums, _ = merge_results(W * H, tasks, run_tasks(scene, tasks, rep, settings))
        dtm = time.perf_counter() - t
        multi.append(W * H * a.spp / dtm)
    print(json.dumps({
        "scene": a.scene, "pixels": W * H, "spp": a.spp, "repeats": a.repeats,
        "rays_per_camera_sample": round(rays / (W * H * a.spp), 3),
        "one_thread_mrays_per_s": round(statistics.median(single) / 1e6, 3),
        "tracer_over_embree_only": round(statistics.median(ratios), 3),
        "threads": default_threads(),
        "all_cores_msamples_per_s": round(statistics.median(multi) / 1e6, 3),
        "all_cores_mrays_per_s": round(statistics.median(multi) * rays / (W * H * a.spp) / 1e6, 3),
        "first_call_s": round(first_call, 3), "import_s": round(t0 - t_import, 3),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }))


if __name__ == "__main__":
    main()
