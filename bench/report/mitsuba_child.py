"""The Mitsuba 3 side of the adapter, run as its own process (`python -m bench.report.mitsuba_child`).

It imports only numpy and Mitsuba: drjit's libLLVM and numba's LLVM never share a process, a hard
abort (drjit with an old libLLVM) cannot take the report down, and the two renderers never compete
for the cores inside one process. Input: a folder written by `mitsuba_adapter.export` (spec.json,
one PLY per material, sky.npy) and a job JSON; output: one JSON object on stdout.

Jobs: {"probe": true} (versions, variants); {"sweep": {variant, spp: [...], repeats, seed,
ref: path.npz}} (per spp: wall times, relMSE and RMSE of each repeat); {"reference": {spp_batch,
max_batches, noise_goal, out: path.npz}} (llvm_ad_rgb batches with distinct seeds); {"means": {variant,
spp, passes, seed}} (per pass, the image's mean RGB: the brightness check of tests/bench).
Timing as in ../shared/peer/mitsuba_render.py: mi.render() up to the finished image (dr.eval +
dr.sync_thread), after one warm-up render (JIT compile or kernel-cache load) per sweep.
"""
from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

PASS_LANES = 1 << 23  # samples per mi.render call: larger spp run as several passes (memory)
RELMSE_EPS = 1e-2


def _setup(variant: str, threads: int):
    import mitsuba as mi
    mi.set_variant(variant)
    import drjit as dr
    dr.set_thread_count(threads)
    return mi, dr


def _scene_dict(mi, folder: str, spec: dict) -> dict:
    cam = spec["camera"]
    T = mi.ScalarTransform4f
    d = {
        "type": "scene",
        "sensor": {
            "type": "perspective", "fov": cam["vfov_deg"], "fov_axis": "y",
            "to_world": T().look_at(origin=cam["position"], target=cam["look_at"], up=cam["up"]),
            "film": {"type": "hdrfilm", "width": cam["width"], "height": cam["height"],
                     "rfilter": {"type": "box"}, "pixel_format": "rgb"},
            "sampler": {"type": "independent"},
        },
    }
    for i, m in enumerate(spec["materials"]):
        bsdf = {"type": "diffuse", "reflectance": {"type": "rgb", "value": m["albedo"]}}
        if m["two_sided"]:
            bsdf = {"type": "twosided", "bsdf": bsdf}
        shape = {"type": "ply", "filename": os.path.join(folder, m["file"]), "face_normals": True,
                 "bsdf": bsdf}
        if max(m["emission"]) > 0:
            shape["emitter"] = {"type": "area", "radiance": {"type": "rgb", "value": m["emission"]}}
        d[f"shape_{i}"] = shape
    env = spec["environment"]
    others = env.get("sun") is not None or any(max(m["emission"]) > 0 for m in spec["materials"])
    if env["type"] == "constant":
        d["env"] = {"type": "constant", "radiance": {"type": "rgb", "value": env["radiance"]}}
    elif env["type"] == "sky":
        exr = os.path.join(folder, "sky.exr")
        if not os.path.exists(exr):
            mi.Bitmap(np.load(os.path.join(folder, "sky.npy")).astype(np.float32)).write(exr)
        d["env"] = {"type": "envmap", "filename": exr}
    if "env" in d and others:  # as tolfarm's NEE: lights and the sun only (mitsuba_adapter docstring)
        d["env"]["sampling_weight"] = 0.0
    sun = env.get("sun")
    if sun:  # bench/report/mitsuba_adapter.sun_disk: a far one-sided disk facing the scene
        p, n, r = sun["position"], sun["normal"], sun["radius"]
        up = [0.0, 1.0, 0.0] if abs(n[1]) < 0.9 else [1.0, 0.0, 0.0]
        d["sun"] = {"type": "disk",
                    "to_world": T().look_at(origin=p, target=[p[k] + n[k] for k in range(3)], up=up)
                    .scale([r, r, 1.0]),
                    "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}},
                    "emitter": {"type": "area", "radiance": {"type": "rgb", "value": sun["radiance"]}}}
    return d


class _Renderer:
    def __init__(self, folder: str, variant: str):
        spec = json.load(open(os.path.join(folder, "spec.json")))
        self.threads = len(os.sched_getaffinity(0))
        self.mi, self.dr = _setup(variant, self.threads)
        mi = self.mi
        t = time.perf_counter()
        self.scene = mi.load_dict(_scene_dict(mi, folder, spec))
        self.load_s = time.perf_counter() - t
        self.integrator = mi.load_dict({"type": "path", "max_depth": spec["max_depth"], "rr_depth": 5})
        film = self.scene.sensors()[0].film()
        self.rfilter = str(film.rfilter()).split("[")[0]
        if self.rfilter != "BoxFilter":
            raise RuntimeError(f"film filter is {self.rfilter}, not BoxFilter")
        self.pixels = spec["camera"]["width"] * spec["camera"]["height"]

    def render(self, spp: int, seed: int) -> tuple[np.ndarray, float, int]:
        """Image, wall seconds, spp actually rendered (a multiple of the pass count)."""
        passes = max(1, -(-spp * self.pixels // PASS_LANES))
        per = -(-spp // passes)
        t = time.perf_counter()
        acc = None
        for p in range(passes):
            img = self.mi.render(self.scene, integrator=self.integrator, spp=per,
                                 seed=seed * 1009 + p)
            self.dr.eval(img)
            self.dr.sync_thread()
            acc = img if acc is None else acc + img
        dt = time.perf_counter() - t
        return np.array(acc, dtype=np.float64)[..., :3] / passes, dt, per * passes


def _versions() -> dict:
    import drjit as dr
    import mitsuba as mi
    return {"mitsuba": mi.__version__, "drjit": dr.__version__,
            "libllvm": os.path.basename(os.environ.get("DRJIT_LIBLLVM_PATH", "")) or None}


def probe(folder: str | None, variant: str) -> dict:
    out = _versions()
    if folder:
        r = _Renderer(folder, variant)
        img, dt, _ = r.render(1, 0)
        out.update(ok=bool(np.isfinite(img).all()), seconds=dt)
    return out


def sweep(folder: str, job: dict) -> dict:
    r = _Renderer(folder, job["variant"])
    ref = np.load(job["ref"])
    img0, cold, _ = r.render(job["spp"][0], 999_999)  # warm-up: JIT / kernel cache
    points = []
    for spp in job["spp"]:
        times, rel, rm = [], [], []
        for rep in range(job["repeats"]):
            img, dt, done = r.render(spp, job["seed"] + 7919 * rep + spp)
            d2 = (img - ref["image"]) ** 2 - ref["var"]
            times.append(dt)
            rel.append(float(np.mean(d2 / (ref["image"] ** 2 + RELMSE_EPS))))
            rm.append(float(np.sqrt(max(np.mean(d2), 0.0))))
        points.append({"spp": done, "times": times, "relmse": rel, "rmse": rm})
    return {"variant": job["variant"], "threads": r.threads, "load_s": r.load_s, "cold_s": cold,
            "rfilter": r.rfilter, "points": points, **_versions()}


def reference(folder: str, job: dict) -> dict:
    r = _Renderer(folder, "llvm_ad_rgb")
    r.render(1, 999_999)
    t0 = time.perf_counter()
    batches = []
    for b in range(job["max_batches"]):
        img, _, done = r.render(job["spp_batch"], 100 + b)
        batches.append(img)
        if b >= 3:
            stack = np.stack(batches)
            noise = np.mean(stack.var(axis=0, ddof=1) / len(batches) / (stack.mean(axis=0) ** 2 + RELMSE_EPS))
            if noise <= job["noise_goal"] or time.perf_counter() - t0 > job["max_seconds"]:
                break
    np.save(job["out"], np.stack(batches))
    return {"batches": len(batches), "spp_batch": done, "seconds": time.perf_counter() - t0}


def runs(folder: str, job: dict) -> dict:
    """`repeats` independent images at `spp` after one untimed warm-up render (JIT and the
    heap at this size, as a sweep's), stacked into job["out"] (.npy): the resolution rows'
    Mitsuba column, whose error is measured from the images' spread (no reference at 512^2 up)."""
    r = _Renderer(folder, job["variant"])
    _, cold, _ = r.render(job["spp"], 999_999)
    images, times = [], []
    for rep in range(job["repeats"]):
        img, dt, done = r.render(job["spp"], job["seed"] + 7919 * rep)
        images.append(img)
        times.append(dt)
    np.save(job["out"], np.stack(images))
    return {"variant": job["variant"], "spp": done, "times": times, "cold_s": cold, "load_s": r.load_s,
            "threads": r.threads, **_versions()}


def means(folder: str, job: dict) -> dict:
    r = _Renderer(folder, job["variant"])
    out = [r.render(job["spp"], job["seed"] + k)[0].reshape(-1, 3).mean(axis=0).tolist()
           for k in range(job["passes"])]
    return {"variant": job["variant"], "means": out, **_versions()}


def main() -> None:
    folder, job = sys.argv[1] or None, json.loads(sys.argv[2])
    if "probe" in job:
        out = probe(folder, job.get("variant", "llvm_ad_rgb"))
    elif "sweep" in job:
        out = sweep(folder, job["sweep"])
    elif "means" in job:
        out = means(folder, job["means"])
    elif "runs" in job:
        out = runs(folder, job["runs"])
    else:
        out = reference(folder, job["reference"])
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
