"""Helpers shared by the farm tests: a small scene and the in-process reference render."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def small_scene(width: int = 32, height: int = 32) -> dict:
    """The example Cornell box at a tiny resolution (same camera, fewer pixels)."""
    scene = json.loads((ROOT / "examples" / "cornell.json").read_text())
    scene["camera"]["width"], scene["camera"]["height"] = width, height
    return scene


def reference_image(scene_doc: dict, spp: int, pilot_spp: int, seed: int) -> np.ndarray:
    """What the farm must produce bit for bit for a uniform job: all pixels' pilot samples
    [0, pilot_spp) (pilot stream, pilot statistics on) merged first, then the final samples
    [0, spp - pilot_spp) (final stream), each rendered by one direct render_task call."""
    from renderer.accum import SampleSums
    from renderer.geometry import compile_scene
    from renderer.scene import load_scene
    from renderer.tracer import STREAM_FINAL, STREAM_PILOT, TraceSettings, render_task

    scene = load_scene(scene_doc)
    cs = compile_scene(scene)
    w, h = scene.camera.width, scene.camera.height
    pix = np.arange(w * h, dtype=np.int64)
    zeros = np.zeros_like(pix)
    settings = TraceSettings(max_depth=scene.max_depth)
    sums = SampleSums.zeros(w * h)
    pilot = render_task(cs, pix, zeros, np.full_like(pix, pilot_spp), None, seed, STREAM_PILOT,
                        settings, pilot=True)
    sums.merge_into(pix, pilot.sums)
    if spp > pilot_spp:
        final = render_task(cs, pix, zeros, np.full_like(pix, spp - pilot_spp), None, seed,
                            STREAM_FINAL, settings)
        sums.merge_into(pix, final.sums)
    return sums.image().reshape(h, w, 3)
