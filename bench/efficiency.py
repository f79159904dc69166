"""Time to a relMSE target: tolfarm rendering to a tolerance against uniform path tracing.

    python bench/efficiency.py [--scene examples/cornell.json] [--target 1e-3] [--repeats 3]

Both renderers run in this process on all cores, in the same run. relMSE = mean over pixels and
channels of (I - ref)^2 / (ref^2 + 1e-2), minus the reference's own noise. The reference: for the
Cornell box, Mitsuba 3's 8192-spp render (tests/data); for other scenes a uniform render of
--ref-spp samples made here (its noise is subtracted the same way). Uniform's time to the target
is its time at --uniform-spp scaled by relMSE / target (relMSE falls as 1/spp); tolfarm's is its
wall time at tolerance = target (pilot included) scaled the same way by what it achieved.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time
from pathlib import Path

import numpy as np

from renderer.budget import Tolerance
from renderer.geometry import compile_scene
from renderer.job import JobSettings
from renderer.pilot_rounds import exact_pilot
from renderer.local import render_to_tolerance
from renderer.scene import load_scene
from renderer.tasks import merge_rendered, run_tasks, uniform_tasks
from renderer.tracer import TraceSettings

ROOT = Path(__file__).parents[1]


def relmse(img, ref, ref_var):
    return float(np.mean(((img - ref) ** 2 - ref_var) / (ref ** 2 + 1e-2)))


def reference(scene, name, trace, spp):
    W, H = scene.camera.width, scene.camera.height
    if name == "cornell" and (W, H) == (256, 256):
        ref = np.load(ROOT / "tests/data/cornell_reference.npy").astype(np.float64)
        se = np.load(ROOT / "tests/data/cornell_reference_stderr.npy").astype(np.float64)
        return ref, se ** 2
    cache = ROOT / "bench" / "out" / f"{name}_{W}_ref_{spp}.npz"
    if cache.exists():
        d = np.load(cache)
        return d["ref"], d["var"]
    tasks = uniform_tasks(W, H, spp)
    sums, _ = merge_rendered(scene, tasks, 12345, W * H, trace)
    ref = sums.image().reshape(H, W, 3)
    var = np.repeat((sums.variance() / np.maximum(sums.count, 1)).reshape(H, W, 1), 3, axis=2)
    cache.parent.mkdir(parents=True, exist_ok=True)
    np.savez(cache, ref=ref, var=var)
    return ref, var


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="examples/cornell.json")
    ap.add_argument("--target", type=float, default=1e-3)
    ap.add_argument("--uniform-spp", type=int, default=64)
    ap.add_argument("--ref-spp", type=int, default=1024)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--pilot", action="append", default=None, metavar="SPP[-CAP]:M1,M2,..",
                    help="pilot configuration(s) to compare in the same run, e.g. 8:3,2,2 (a fixed pilot of 8 "
                         "samples) or 4-8:2,2 (4, grown up to 8 where the final stage dwarfs it); default: JobSettings'")
    ap.add_argument("--share", type=float, action="append", default=None,
                    help="VerifySettings.share to compare in the same run (1.0: one final round; default: "
                         "JobSettings'); with --pilot, every pair")
    ap.add_argument("--no-nee", action="store_true", help="pure path tracing (both renderers)")
    ap.add_argument("--size", type=int, default=None, help="render at size^2 instead of the scene's own")
    a = ap.parse_args()
    raw = json.loads(Path(a.scene).read_text())
    if a.size:
        raw["camera"]["width"] = raw["camera"]["height"] = a.size
    doc = load_scene(raw)
    scene = compile_scene(doc)
    name = Path(a.scene).stem
    trace = TraceSettings(max_depth=doc.max_depth, nee=not a.no_nee)
    tol = Tolerance(mode="image_relmse", value=a.target)
    configs = {}
    for c in a.pilot or [None]:
        if c is None:
            job = JobSettings(tolerance=tol)
        else:
            spp, rates = c.split(":")
            lo, _, hi = spp.partition("-")
            job = JobSettings(tolerance=tol, **exact_pilot(int(lo)), cost_pilot_spp=int(hi or lo),
                              pilot_rates=tuple(int(x) for x in rates.split(",")))
        for share in a.share or [job.verify.share]:
            j = dataclasses.replace(job, verify=dataclasses.replace(job.verify, share=share))
            configs[f"{j.pilot_spp}-{j.cost_pilot_spp}:{','.join(map(str, j.pilot_rates))} share {share}"] = j
    W, H = scene.camera.width, scene.camera.height
    # tiles small enough that a small image still gives every core tasks, for both renderers (a
    # 32^2 image was one uniform task on one core, which made uniform look ~2x slower there); the
    # rule of bench/report/scenes.tile_for, restated: this file also runs as a script, without
    # the bench package on its path
    tile = int(min(32, max(8, min(W, H) // 4)))
    configs = {k: dataclasses.replace(j, tile=tile) for k, j in configs.items()}
    ref, ref_var = reference(scene, name, trace, a.ref_spp)
    run_tasks(scene, uniform_tasks(W, H, 1)[:4], 0, trace)  # warm: compile / load kernels
    uni = []
    tol_t = {k: [] for k in configs}
    pilot_share = {k: [] for k in configs}
    pilot_spp = {k: [] for k in configs}
    achieved = {k: [] for k in configs}
    for rep in range(a.repeats):
        tasks = uniform_tasks(W, H, a.uniform_spp, tile=tile)
        t = time.perf_counter()
        sums, _ = merge_rendered(scene, tasks, 100 + rep, W * H, trace)  # as render_to_tolerance merges
        dt = time.perf_counter() - t
        uni.append(dt * relmse(sums.image().reshape(H, W, 3), ref, ref_var) / a.target)
        for k, job in configs.items():
            t = time.perf_counter()
            res = render_to_tolerance(scene, job, seed=200 + rep, trace=trace)
            dt = time.perf_counter() - t
            got = relmse(res.out.image, ref, ref_var)
            achieved[k].append(got)
            tol_t[k].append(dt * got / a.target)
            pilot_share[k].append(res.summary["times_s"]["pilot"] / dt)
            pilot_spp[k].append(res.summary["pilot"]["spp"])
    u = statistics.median(uni)
    print(json.dumps({
        "scene": name, "target_relmse": a.target, "repeats": a.repeats, "nee": not a.no_nee,
        "uniform_time_to_target_s": round(u, 2),
        "size": [W, H],
        "reference": "Mitsuba 3 8192 spp" if (name, W, H) == ("cornell", 256, 256) else f"tolfarm uniform {a.ref_spp} spp",
        "tolfarm": {k: {
            "pilot": k,
            "time_to_target_s": round(statistics.median(tol_t[k]), 2),
            "speedup_vs_uniform": round(u / statistics.median(tol_t[k]), 3),
            "achieved_relmse": [round(x, 7) for x in achieved[k]],
            "achieved_over_requested": round(statistics.median(achieved[k]) / a.target, 3),
            "pilot_share_of_time": round(statistics.median(pilot_share[k]), 3),
            "pilot_spp": pilot_spp[k],
        } for k in configs},
    }, indent=1))


if __name__ == "__main__":
    main()
