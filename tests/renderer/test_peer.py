"""Correctness against a peer: the Cornell box agrees with Mitsuba 3's 8192-spp reference.

tests/data/cornell_reference*.npy come from ../shared/refs/cornell (Mitsuba 3.9.1, llvm_ad_rgb,
path max_depth 8, box filter); see tests/data/README.md.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from renderer.geometry import compile_scene
from renderer.scene import load_scene
from renderer.tasks import merge_results, run_tasks, uniform_tasks

ROOT = Path(__file__).parents[2]


def test_cornell_matches_mitsuba_reference():
    assert_matches_mitsuba_reference(compile_scene(load_scene(ROOT / "examples" / "cornell.json")))


def assert_matches_mitsuba_reference(scene) -> None:
    """A compiled Cornell box renders (8 passes x 8 spp) to Mitsuba's reference: per-channel mean
    t-test and relMSE x spp in the band of noise only."""
    ref = np.load(ROOT / "tests" / "data" / "cornell_reference.npy").astype(np.float64)
    ref_se = np.load(ROOT / "tests" / "data" / "cornell_reference_stderr.npy").astype(np.float64)
    W, H = scene.camera.width, scene.camera.height
    passes, spp = 8, 8
    means, images = [], []
    for p in range(passes):
        tasks = uniform_tasks(W, H, spp)
        sums, _ = merge_results(W * H, tasks, run_tasks(scene, tasks, seed=1000 + p))
        img = sums.image().reshape(H, W, 3)
        images.append(img)
        means.append(img.reshape(-1, 3).mean(axis=0))
    means = np.array(means)
    # no mean bias per channel beyond the noise (t with 7 dof; the reference's own error is 1e-5)
    se = means.std(axis=0, ddof=1) / np.sqrt(passes)
    t = (means.mean(axis=0) - ref.reshape(-1, 3).mean(axis=0)) / np.hypot(se, 2e-6)
    assert np.all(np.abs(t) < 4.0), t
    # the error of the 64-spp average is noise only: relMSE x spp as Mitsuba's own (0.275), now that a
    # vertex's NEE comes before the classic roulette as in Mitsuba (0.31 when it was roulette-d too)
    img = np.mean(images, axis=0)
    ref_noise = np.mean(ref_se ** 2 / (ref ** 2 + 1e-2))
    rel = np.mean((img - ref) ** 2 / (ref ** 2 + 1e-2)) - ref_noise
    assert 0.22 < rel * passes * spp < 0.30, rel * passes * spp
