"""The chunk loop in one numba call (renderer.wavefront_kernels) gives the bytes of the Python
loop it replaces (renderer.tracer._trace_chunk), for final and pilot tasks, on both backends
numba can call, whether or not the ray buffers must grow mid-level."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import renderer.tracer as tracer
from renderer.accel import Accel, get_accel
from renderer.geometry import compile_scene
from renderer.scene import load_scene
from renderer.tasks import Task, run_tasks
from renderer.tracer import STREAM_FINAL, STREAM_PILOT, TraceSettings, render_task

EXAMPLES = Path(__file__).parents[2] / "examples"
SUM_FIELDS = ("sum_rgb", "sum2_rgb", "count", "mean", "m2", "rays", "odd_sum_rgb", "odd_sum2_rgb", "odd_count")
PILOT_FIELDS = ("s2_sum", "h_sum", "n_int", "n_par", "rays")


def small(name: str, w: int = 40, h: int = 32):
    doc = json.loads((EXAMPLES / f"{name}.json").read_text())
    doc["camera"]["width"], doc["camera"]["height"] = w, h
    return compile_scene(load_scene(doc))


def mixed_tasks(n_pixels: int, seed: int) -> list[Task]:
    """Final tasks with splitting and roulette rates on 1-3 levels and pilot tasks, pixels
    repeated and out of order, sample ranges anywhere."""
    rng = np.random.default_rng(seed)
    tasks = []
    for k in range(6):
        px = rng.choice(n_pixels, 150, replace=True).astype(np.int64)
        L = 1 + k % 3
        first = rng.integers(0, 50, 150)
        if k % 2:
            rates = rng.choice([0.2, 0.7, 1.0, 1.5, 3.3, 8.0, 40.0], (150, L))
            tasks.append(Task(px, first, rng.integers(0, 9, 150), rates, stream=STREAM_FINAL))
        else:
            rates = rng.choice([2.0, 3.0, 4.0], (150, L))
            tasks.append(Task(px, first, rng.integers(1, 5, 150), rates, stream=STREAM_PILOT, pilot=True))
    tasks.append(Task(np.arange(60, dtype=np.int64), np.zeros(60, np.int64), np.full(60, 3, np.int64), None))
    return tasks


def run_fresh(scene, tasks, settings):
    """Render with no spare buffers left from earlier tasks, so that they grow from nothing."""
    tracer._spare.clear()
    return run_tasks(scene, tasks, 7, settings, threads=2)


@pytest.mark.parametrize("name,backend", [("cornell", "brute"), ("mountain_low", "packets")])
@pytest.mark.parametrize("settings", [TraceSettings(), TraceSettings(chunk_rays=300),
                                      TraceSettings(nee=False, max_depth=5, rr_depth=2)])
def test_fused_chunks_give_the_python_loops_bytes(name, backend, settings, monkeypatch):
    scene = small(name)
    assert get_accel(scene).backend == backend and get_accel(scene).kernel_handle() is not None
    tasks = mixed_tasks(40 * 32, seed=2)
    fused = run_fresh(scene, tasks, settings)
    monkeypatch.setattr(Accel, "kernel_handle", lambda self: None)  # every chunk through _trace_chunk
    loop = run_fresh(scene, tasks, settings)
    for a, b in zip(fused, loop):
        for f in SUM_FIELDS:
            assert np.array_equal(getattr(a.sums, f), getattr(b.sums, f)), f
        assert (a.pilot is None) == (b.pilot is None)
        if a.pilot is not None:
            for f in PILOT_FIELDS:
                assert np.array_equal(getattr(a.pilot, f), getattr(b.pilot, f)), f
    assert sum(int(r.sums.rays.sum()) for r in fused) > 4 * sum(int(t.sample_count.sum()) for t in tasks)


def test_embreex_stays_in_python():
    """numba cannot call embreex's scene: that backend keeps the Python loop, and renders the
    packet backend's bytes but for the rare ray through an edge (renderer.accel)."""
    scene = small("mountain_low", 24, 24)
    acc = Accel(scene.vertices_f32, backend="embreex")
    assert acc.kernel_handle() is None
    px = np.arange(24 * 24, dtype=np.int64)
    args = (np.zeros(px.shape[0], np.int64), np.full(px.shape[0], 4, np.int64), None, 3)
    slow = render_task(scene, px, *args, accel=acc).sums
    fast = render_task(scene, px, *args).sums
    assert np.all(slow.count == 4) and np.all(np.isfinite(slow.sum_rgb))
    assert np.mean(np.all(slow.sum_rgb == fast.sum_rgb, axis=1)) > 0.95
