"""The report's hard scene is as bright in tolfarm as in Mitsuba 3 (scalar_rgb, in a child process).

Regression test: examples/gap_room.json was 5% darker in tolfarm at max_depth 8 (1.2% at 3, 6.5%
at 16): NEE shadow rays towards the attic's panel, seen at a grazing angle from the slab below it,
hit the panel's own plane before their end and counted as blocked (tests/renderer/
test_grazing_light.py pins the cause without Mitsuba). Skipped when Mitsuba is not installed (a
bench-only dependency).
"""
from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from bench.report import mitsuba_adapter, scenes
from renderer.tasks import merge_results, run_tasks, uniform_tasks

pytestmark = pytest.mark.skipif(importlib.util.find_spec("mitsuba") is None,
                                reason="mitsuba not installed (bench-only dependency)")

SIZE, SPP, PASSES = 16, 256, 8  # ~0.35% standard error on the mean per renderer; the bug was 5.5%


def _tolfarm_means(scene) -> np.ndarray:
    out = []
    for p in range(PASSES):
        tasks = uniform_tasks(SIZE, SIZE, SPP)
        sums, _ = merge_results(SIZE * SIZE, tasks, run_tasks(scene.compiled, tasks, seed=100 + p,
                                                               settings=scene.trace))
        out.append(sums.image().mean(axis=0))
    return np.array(out)


def test_gap_room_mean_brightness_matches_mitsuba(tmp_path):
    scene = scenes.load("gap_room", size=(SIZE, SIZE))
    ours = _tolfarm_means(scene).sum(axis=1)
    theirs = mitsuba_adapter.MitsubaAdapter(timeout=300, tmp=tmp_path).means(
        scene, "scalar_rgb", SPP, PASSES, seed=1).sum(axis=1)
    se = np.hypot(ours.std(ddof=1), theirs.std(ddof=1)) / np.sqrt(PASSES)
    diff = theirs.mean() - ours.mean()
    assert abs(diff / se) < 4.0, (theirs.mean() / ours.mean() - 1, diff / se)
