"""Load every kernel a worker runs before its first task.

A fresh process pays numba's cache load (or compilation) and Embree's first build inside its first
task: measured by bench/farm_scaling.py, the first pilot task of a new worker took 0.94 CPU s and
4.7 s of wall at load average 5 (0.04 s / 0.2 s warm), while the other workers waited for it at
the stage barrier. Rendering a tiny job to a tolerance runs the same kernels a real job does
(pilot tasks with their tree statistics, the rate optimiser of the scheduling stage, final tasks
with per-pixel rates, with and without next-event estimation), in a fraction of a second once
they are cached.
"""
from __future__ import annotations

import time

import numpy as np

from .budget import Tolerance
from .geometry import compile_scene
from .job import JobSettings
from .local import render_to_tolerance
from .scene import load_scene
from .tracer import TraceSettings

# 4 x 4 pixels: a floor under a small panel light and a sky, so every kernel sees hits, misses,
# emitters and the environment
WARM_SCENE = {
    "camera": {"position": [0, 1, 3], "look_at": [0, 0, 0], "up": [0, 1, 0], "vfov_deg": 60,
               "width": 4, "height": 4},
    "materials": {"floor": {"albedo": [0.5, 0.5, 0.5]},
                  "lamp": {"albedo": [0, 0, 0], "emission": [5, 5, 5]}},
    "shapes": [{"type": "quad", "corner": [-2, 0, -2], "edge_u": [0, 0, 4], "edge_v": [4, 0, 0],
                "material": "floor"},
               {"type": "quad", "corner": [-0.5, 1.5, -0.5], "edge_u": [1, 0, 0], "edge_v": [0, 0, 1],
                "material": "lamp"}],
    "environment": {"type": "constant", "radiance": [0.2, 0.2, 0.2]},
    "max_depth": 4,
}


# Further jobs, each for kernels (or argument types) the 4 x 4 image_relmse jobs never reach:
# (width, tolerance mode, value). The pixel modes' pooling, rate tightening and verification
# kernels; the sparse pilot round (renderer.sparse_pilot: image_relmse from MIN_SIDE = 64 px, its
# block classes, corner rays and block pooling) and its second final round. Without them a first
# `tolfarm render --tolerance` said "loading the renderer's kernels ... 0.3 s" and then compiled
# for ~20 s in its pilot and scheduling with the bar at 0 (Cornell image_relmse 1e-3).
WARM_JOBS = ((16, "pixel_relative", 0.05), (16, "pixel_absolute", 0.02), (64, "image_relmse", 0.001))


def warm_up() -> dict:
    """Render WARM_SCENE to a tolerance, with and without NEE, on one thread; then WARM_JOBS
    (NEE on) and one query of each Embree call the tracer's kernels do not make themselves.

    Returns {"seconds": wall time, "images": [(4, 4, 3) float64 per setting]}."""
    t = time.perf_counter()
    scene = compile_scene(load_scene(WARM_SCENE))
    job = JobSettings(tolerance=Tolerance(mode="image_relmse", value=0.05), tile=2, pilot_spp=2)
    images = []
    for nee in (True, False):
        res = render_to_tolerance(scene, job, seed=0, trace=TraceSettings(max_depth=4, nee=nee), threads=1)
        images.append(np.asarray(res.out.image))
    for width, mode, value in WARM_JOBS:
        doc = {**WARM_SCENE, "camera": {**WARM_SCENE["camera"], "width": width, "height": width},
               "environment": {"type": "constant", "radiance": [0, 0, 0]}}  # a black sky: pixels without hits
        render_to_tolerance(compile_scene(load_scene(doc)), JobSettings(tolerance=Tolerance(mode=mode, value=value)),
                            seed=0, trace=TraceSettings(max_depth=4, nee=True), threads=1)
    _warm_accel(scene)
    return {"seconds": time.perf_counter() - t, "images": images}


def _warm_accel(scene) -> None:
    """Closest-hit and occlusion queries through renderer.accel.Accel on both of its numba
    backends (the sparse round's corner rays and the emitter outlines call them directly; a scene
    of over BRUTE_MAX_TRIANGLES triangles takes Embree's packets)."""
    from .accel import Accel

    origins = np.zeros((1, 3), np.float32)
    dirs = np.array([[0, -1, 0]], np.float32)
    for backend in ("brute", "packets"):
        accel = Accel(scene.vertices_f32, backend)
        accel.intersect(origins, dirs)
        accel.occluded(origins, dirs, np.ones(1, np.float32))
