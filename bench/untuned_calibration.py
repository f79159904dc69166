"""Is the tolerance honoured on scenes the defaults were not tuned on? (a QA sweep of session 28)

    python bench/untuned_calibration.py [--seeds 24] [--ref-spp 32768] [SCENE ...]

The scenes of bench/untuned_scenes.py at 48^2 (and `coloured@pt`: that scene under pure path
tracing), each mode at the two tolerances the sweep chose (~8 and ~128 camera samples per pixel
on average), `--seeds` renders each. Scored from the seeds' spread (unbiased, blind to the
reference's noise): image_relmse achieved relMSE over the requested; the pixel modes mean
(error / target)^2 over the pixels the plan sized (N > 1 in most seeds: a pixel at n_min has less
variance than its target by design); z: the image-wide z of the seeds' mean image against a
uniform reference (NEE on, cached in bench/out/ under a hash of renderer/'s sources), ~N(0, 1) if
unbiased. Band of issue 3: [0.7, 1.3] (pixel modes), within 30% (image_relmse).

24 seeds by default (~5 min with the references cached): a point's score rests on a few pixels'
heavy-tailed errors, and at 6 seeds (the default until session 33) grazing_sun's image_relmse
read 1.49 and coloured@pt's pixel_absolute 1.52 where 24 seeds give 1.25 and 1.07.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from renderer.budget import Tolerance
from renderer.geometry import compile_scene
from renderer.job import JobSettings
from renderer.local import render_to_tolerance
from renderer.scene import load_scene
from renderer.tasks import merge_rendered, uniform_tasks
from renderer.tracer import TraceSettings
from source_hash import renderer_hash  # bench/, this script's folder
from untuned_scenes import SCENES

OUT = Path(__file__).parent / "out"
FLOOR, EPS = 0.1, 1e-2  # the defaults (renderer.budget.BudgetSettings)
# (mode, tolerances) per scene: the sweep's, found by probing for ~8 and ~128 samples per pixel
POINTS = {
    "tiny_light": {"pixel_absolute": (0.255, 0.0637), "pixel_relative": (0.399, 0.1), "image_relmse": (0.0588, 0.00658)},
    "window_sky": {"pixel_absolute": (0.05, 0.0112), "pixel_relative": (0.401, 0.1), "image_relmse": (0.109, 0.01)},
    "dark_room": {"pixel_absolute": (0.017, 0.00377), "pixel_relative": (0.0835, 0.0209), "image_relmse": (0.000271, 7.43e-6)},
    "white_deep": {"pixel_absolute": (0.0767, 0.0192), "pixel_relative": (0.207, 0.0518), "image_relmse": (0.0254, 0.00159)},
    "coloured": {"pixel_absolute": (0.222, 0.05), "pixel_relative": (0.819, 0.205), "image_relmse": (0.003, 0.000209)},
    "corridor": {"pixel_absolute": (0.914, 0.228), "pixel_relative": (0.883, 0.221), "image_relmse": (0.189, 0.0118)},
    "many_lights": {"pixel_absolute": (0.87, 0.183), "pixel_relative": (3.33, 0.832), "image_relmse": (0.101, 0.0068)},
    "grazing_sun": {"pixel_absolute": (0.0218, 0.00482), "pixel_relative": (0.0712, 0.0131), "image_relmse": (0.00149, 9.29e-5)},
    "big_emitter": {"pixel_absolute": (0.144, 0.036), "pixel_relative": (0.293, 0.0733), "image_relmse": (0.0462, 0.003)},
    "coloured@pt": {"pixel_absolute": (0.817, 0.0758), "pixel_relative": (1.48, 0.37), "image_relmse": (0.573, 0.0358)},
}


def load(name: str):
    """(compiled scene, trace settings) of `name` or `name@pt` (pure path tracing)."""
    base, _, variant = name.partition("@")
    model = load_scene(SCENES[base])
    return compile_scene(model), TraceSettings(max_depth=model.max_depth, nee=variant != "pt")


def reference(name: str, spp: int, batches: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) uniform reference with NEE, and (n,) the variance of its scalar (batch spread)."""
    base = name.partition("@")[0]
    path = OUT / f"untuned_ref_{base}_{spp}_{renderer_hash()}.npz"
    if path.exists():
        d = np.load(path)
        return d["ref"], d["svar"]
    scene, trace = load(base)
    W, H = scene.camera.width, scene.camera.height
    imgs = [merge_rendered(scene, uniform_tasks(W, H, spp // batches, tile=16), 10_000 + b, W * H, trace)[0].image()
            for b in range(batches)]
    x = np.array(imgs)
    OUT.mkdir(exist_ok=True)
    np.savez(path, ref=x.mean(0), svar=x.mean(2).var(0, ddof=1) / batches)
    return x.mean(0), x.mean(2).var(0, ddof=1) / batches


def score(name: str, mode: str, t: float, seeds: int, ref: np.ndarray, svar: np.ndarray) -> dict:
    scene, trace = load(name)
    imgs, counts, times, preds = [], [], [], []
    for seed in range(seeds):
        t0 = time.perf_counter()
        res = render_to_tolerance(scene, JobSettings(tolerance=Tolerance(mode=mode, value=t)), seed=seed, trace=trace)
        times.append(time.perf_counter() - t0)
        imgs.append(res.out.image.reshape(-1, 3))
        counts.append(res.final.count)
        preds.append(res.summary["tolerance"]["predicted_error"])
    x, N = np.array(imgs), np.array(counts)
    if mode == "image_relmse":
        achieved = float(np.mean(np.var(x, 0, ddof=1) / (ref ** 2 + EPS))) / t
    else:
        ref_s = ref.mean(1)
        target = np.full(ref_s.shape, t) if mode == "pixel_absolute" else t * np.maximum(ref_s, FLOOR)
        q = np.var(x.mean(2), 0, ddof=1) / target ** 2
        sized = (N > 1).mean(0) > 0.5
        achieved = float(q[sized].mean()) if sized.any() else float("nan")
    d = x.mean(2).mean(0) - ref.mean(1)
    v = x.mean(2).var(0, ddof=1) / seeds + svar
    return {"scene": name, "mode": mode, "tol": t, "achieved": round(achieved, 3),
            "predicted": round(float(np.mean(preds)) / t, 3), "spp": round(float(N.mean()), 1),
            "z": round(float(d.sum() / np.sqrt(v.sum())), 2), "time_s": round(float(np.median(times)), 3),
            "finite": bool(np.isfinite(x).all())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("scenes", nargs="*", default=list(POINTS))
    ap.add_argument("--seeds", type=int, default=24)
    ap.add_argument("--ref-spp", type=int, default=32768)
    a = ap.parse_args()
    rows = []
    for name in a.scenes:
        ref, svar = reference(name, a.ref_spp)
        for mode, tols in POINTS[name].items():
            for t in tols:
                rows.append(score(name, mode, t, a.seeds, ref, svar))
                print(json.dumps(rows[-1]), flush=True)
    band = [r for r in rows if 0.7 <= r["achieved"] <= 1.3]
    over = [r for r in rows if r["achieved"] > 1.3]
    print(f"# {len(band)} of {len(rows)} points in [0.7, 1.3]; over: "
          + ", ".join(f"{r['scene']} {r['mode']} {r['tol']:g} {r['achieved']}" for r in over))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
