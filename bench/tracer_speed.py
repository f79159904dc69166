"""Speed of the path tracer against its bare ray queries on the same rays, and against Mitsuba 3 in the same run.

    python bench/tracer_speed.py [--scene examples/cornell.json] [--spp 16] [--repeats 3] [--mitsuba]

1. One thread: the scene rendered uniformly by one render_task with an instrumented Accel that
   times every ray query (of the backend get_accel picks: Embree, or the brute force of a small
   scene), so "tracer_over_embree_only" = full tracer rays/s / queries-only rays/s compares the
   same rays in the same run (the limit: a tracer with free shading; the key keeps its old name).
   Reported on wall-clock time and on the thread's CPU time (the latter is robust to other
   processes taking the core away).
   1b. The same render with each backend of renderer.accel (embreex's one-ray loop, Embree's
   8-ray packets from numba, the brute force), interleaved: the speed-ups and whether embreex's
   and the packets' images agree.
   The instrumented Accel makes the tracer run its level loop in Python (renderer.tracer.
   _trace_chunk), the only place the ray queries can be timed from outside.
2. All cores: the same render cut into tiles on every core (renderer.tasks.run_tasks), camera
   samples/s, and its relMSE against Mitsuba's 8192-spp reference (tests/data/cornell_reference.npy).
   2b. Small renders on all cores, the chunk loop in one numba call (renderer.wavefront_kernels,
   the default) against the same loop in Python, interleaved, on the same tasks (uniform tiles of
   16 and 32 px at 1, 4 and 16 spp, and the pilot's first round): seconds, the ratio, and that
   the bytes are the same (so the error is too).
3. With --mitsuba (Cornell box only): Mitsuba 3 `llvm_ad_rgb`, `path` integrator, same resolution,
   spp, max depth and rr depth, box filter, same thread count, rendered in this process interleaved
   with step 2 (so both see the same machine load); camera samples/s, relMSE against the same
   reference, and the ratio tolfarm / Mitsuba. Mitsuba is a bench-only dependency:

       pip install mitsuba            # 3.6 or newer
       apt-get install -y libllvm19   # Debian 12's LLVM 15 aborts drjit's llvm backend

   DRJIT_LIBLLVM_PATH is taken from the environment or set to libLLVM 19 where Debian puts it.

Every figure is the median of --repeats. Also reports the first call (numba compilation or cache
load, Embree build) and the peak RSS of the tracer alone (measured before Mitsuba is loaded).
relMSE = mean over pixels and channels of (I - ref)^2 / (ref^2 + 1e-2), as the Mitsuba peer script
(../shared/peer, beside the repository) computes it.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import resource
import statistics
import time
from pathlib import Path

import numpy as np

t_import = time.perf_counter()
from renderer.accel import Accel, backend_for
from renderer.budget import Tolerance
from renderer.geometry import compile_scene
from renderer.job import JobSettings
from renderer.pilot_rounds import pilot_tasks
from renderer.scene import load_scene
from renderer.tasks import merge_results, run_tasks, uniform_tasks
from renderer.tracer import TraceSettings, render_task
from renderer.workpool import default_threads

ROOT = Path(__file__).parents[1]
REFERENCE = ROOT / "tests" / "data" / "cornell_reference.npy"
LLVM_GLOBS = ("/usr/lib/*-linux-gnu/libLLVM.so.19*", "/usr/lib/*-linux-gnu/libLLVM-19.so*",
              "/usr/lib/llvm-19/lib/libLLVM.so*")


class TimedAccel(Accel):
    """Accel that adds up the wall and thread-CPU seconds spent inside its ray queries (Embree,
    or the brute force a small scene gets: the backend renderer.accel.get_accel would pick)."""

    def __init__(self, v):
        super().__init__(v, backend_for(v.shape[0]))
        self.seconds = self.cpu_seconds = 0.0
        self.rays = 0

    def _timed(self, f, *args):
        t, c = time.perf_counter(), time.thread_time()
        r = f(*args)
        self.seconds += time.perf_counter() - t
        self.cpu_seconds += time.thread_time() - c
        self.rays += args[0].shape[0]
        return r

    def kernel_handle(self):
        return None  # numba kernels would call the backend past the timers

    def intersect(self, o, d):
        return self._timed(super().intersect, o, d)

    def occluded(self, o, d, tmax):
        return self._timed(super().occluded, o, d, tmax)


def relmse(img: np.ndarray, ref: np.ndarray) -> float:
    return float(np.mean((img - ref) ** 2 / (ref ** 2 + 1e-2)))


class MitsubaPeer:
    """Mitsuba 3's built-in Cornell box (the scene examples/cornell.json converts), box filter."""

    def __init__(self, width: int, height: int, max_depth: int, rr_depth: int, threads: int):
        if not os.environ.get("DRJIT_LIBLLVM_PATH"):
            hits = sorted(h for g in LLVM_GLOBS for h in glob.glob(g))
            if not hits:
                raise SystemExit("error: --mitsuba needs libLLVM 19: apt-get install -y libllvm19 "
                                 "(or set DRJIT_LIBLLVM_PATH)")
            os.environ["DRJIT_LIBLLVM_PATH"] = hits[0]
        try:
            import drjit as dr
            import mitsuba as mi
        except ImportError:
            raise SystemExit("error: --mitsuba needs Mitsuba 3: pip install mitsuba") from None
        mi.set_variant("llvm_ad_rgb")
        dr.set_thread_count(threads)
        d = mi.cornell_box()
        d["sensor"]["film"]["rfilter"] = {"type": "box"}
        d["sensor"]["film"]["width"], d["sensor"]["film"]["height"] = width, height
        self.mi, self.dr = mi, dr
        self.scene = mi.load_dict(d)
        self.integrator = mi.load_dict({"type": "path", "max_depth": max_depth, "rr_depth": rr_depth})
        self.version = mi.__version__

    def render(self, spp: int, seed: int) -> tuple[float, np.ndarray]:
        """(seconds, image (H, W, 3) float64): mi.render up to the finished image, not the copy."""
        t = time.perf_counter()
        img = self.mi.render(self.scene, integrator=self.integrator, spp=spp, seed=seed)
        self.dr.eval(img)
        self.dr.sync_thread()
        dt = time.perf_counter() - t
        return dt, np.array(img, dtype=np.float64)[..., :3]


def one_thread(scene, settings, spp: int, seed: int) -> dict:
    """Step 1: tracer vs ray-queries-only on the same rays, one render_task on this thread."""
    W, H = scene.camera.width, scene.camera.height
    acc = TimedAccel(scene.vertices_f32)
    t, c = time.perf_counter(), time.thread_time()
    res = render_task(scene, np.arange(W * H, dtype=np.int64), np.zeros(W * H, np.int64),
                      np.full(W * H, spp, np.int64), None, seed, settings=settings, accel=acc)
    dt, dc = time.perf_counter() - t, time.thread_time() - c
    rays = int(res.sums.rays.sum())
    assert rays == acc.rays
    return {"mrays": rays / dt / 1e6, "mrays_cpu": rays / dc / 1e6, "ratio": acc.seconds / dt,
            "ratio_cpu": acc.cpu_seconds / dc,
            "rays_per_sample": rays / (W * H * spp)}


def backends(scene, settings, spp: int, repeats: int) -> dict:
    """Step 1b: one render_task per backend, interleaved, the same rays: seconds (median of
    repeats after one untimed warm-up each) and whether the images are the same bytes (the
    brute force's differs where a ray through an edge went to the other triangle)."""
    W, H = scene.camera.width, scene.camera.height
    args = (scene, np.arange(W * H, dtype=np.int64), np.zeros(W * H, np.int64), np.full(W * H, spp, np.int64), None, 7)
    accs = {b: Accel(scene.vertices_f32, b) for b in ("embreex", "packets", "brute")}
    times = {b: [] for b in accs}
    images = {}
    for rep in range(repeats + 1):
        for b, acc in accs.items():
            t = time.perf_counter()
            images[b] = render_task(*args, settings=settings, accel=acc).sums.sum_rgb
            if rep:
                times[b].append(time.perf_counter() - t)
    med = {b: statistics.median(v) for b, v in times.items()}
    return {"one_thread_s_embreex": round(med["embreex"], 4), "one_thread_s_packets": round(med["packets"], 4),
            "one_thread_s_brute": round(med["brute"], 4), "backend": backend_for(scene.vertices_f32.shape[0]),
            "packets_speedup": round(med["embreex"] / med["packets"], 3),
            "brute_speedup_over_packets": round(med["packets"] / med["brute"], 3),
            "packets_same_image": bool(np.array_equal(images["embreex"], images["packets"]))}


def all_cores(scene, settings, spp: int, seed: int, ref: np.ndarray | None) -> tuple[float, float | None]:
    """Step 2: (camera samples/s, relMSE or None) of a tiled render on all cores."""
    W, H = scene.camera.width, scene.camera.height
    tasks = uniform_tasks(W, H, spp)
    t = time.perf_counter()
    sums, _ = merge_results(W * H, tasks, run_tasks(scene, tasks, seed, settings))
    dt = time.perf_counter() - t
    img = sums.image().reshape(H, W, 3)
    return W * H * spp / dt, (relmse(img, ref) if ref is not None else None)


def fused_vs_python(scene, settings, repeats: int) -> dict:
    """Step 2b: median seconds of small renders with the chunk loop in numba and in Python."""
    W, H = scene.camera.width, scene.camera.height
    job = JobSettings(tolerance=Tolerance(mode="image_relmse", value=1e-3))
    cases = {f"tile{t}_spp{spp}": uniform_tasks(W, H, spp, tile=t) for t in (16, 32) for spp in (1, 4, 16)}
    cases["pilot_round1"] = pilot_tasks(W, H, job)
    out = {}
    for name, tasks in cases.items():
        times = {"numba": [], "python": []}
        same = True
        for rep in range(repeats + 1):
            got = {}
            for mode in ("numba", "python"):
                saved = Accel.kernel_handle
                if mode == "python":
                    Accel.kernel_handle = lambda self: None
                try:
                    t = time.perf_counter()
                    got[mode] = run_tasks(scene, tasks, rep, settings)
                    dt = time.perf_counter() - t
                finally:
                    Accel.kernel_handle = saved
                if rep:
                    times[mode].append(dt)
            same = same and all(np.array_equal(a.sums.sum_rgb, b.sums.sum_rgb) for a, b in zip(got["numba"], got["python"]))
        med = {m: statistics.median(v) for m, v in times.items()}
        out[name] = {"numba_s": round(med["numba"], 4), "python_s": round(med["python"], 4),
                     "speedup": round(med["python"] / med["numba"], 3), "same_bytes": same, "tasks": len(tasks)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="examples/cornell.json")
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--mitsuba", action="store_true", help="also render Mitsuba 3's Cornell box in the same run")
    a = ap.parse_args()
    scene_doc = load_scene(Path(a.scene))
    scene = compile_scene(scene_doc)
    W, H = scene.camera.width, scene.camera.height
    settings = TraceSettings(max_depth=scene_doc.max_depth)
    cornell = Path(a.scene).resolve() == (ROOT / "examples" / "cornell.json").resolve()
    ref = np.load(REFERENCE).astype(np.float64) if cornell else None
    if a.mitsuba and not cornell:
        raise SystemExit("error: --mitsuba compares on the Cornell box only (examples/cornell.json)")
    t0 = time.perf_counter()
    render_task(scene, np.arange(64, dtype=np.int64), np.zeros(64, np.int64), np.ones(64, np.int64), None, 0,
                settings=settings)
    first_call = time.perf_counter() - t0
    threads = default_threads()
    load0 = os.getloadavg()[0]

    singles = [one_thread(scene, settings, a.spp, rep) for rep in range(a.repeats)]
    ours = [all_cores(scene, settings, a.spp, 100 + rep, ref) for rep in range(a.repeats)]
    peak_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out = {
        "scene": a.scene, "pixels": W * H, "spp": a.spp, "max_depth": settings.max_depth, "repeats": a.repeats,
        "rays_per_camera_sample": round(singles[0]["rays_per_sample"], 3),
        "one_thread_mrays_per_s": round(statistics.median(s["mrays"] for s in singles), 3),
        "one_thread_mrays_per_cpu_s": round(statistics.median(s["mrays_cpu"] for s in singles), 3),
        "tracer_over_embree_only": round(statistics.median(s["ratio"] for s in singles), 3),
        "tracer_over_embree_only_cpu_time": round(statistics.median(s["ratio_cpu"] for s in singles), 3),
        "threads": threads,
        **backends(scene, settings, a.spp, a.repeats),
        "small_renders_numba_vs_python_loop": fused_vs_python(scene, settings, max(a.repeats, 5)),
    }
    if a.mitsuba:
        peer = MitsubaPeer(W, H, settings.max_depth, settings.rr_depth, threads)
        peer.render(a.spp, 1_000_003)  # JIT compile / kernel-cache load, not timed
        ours, theirs = [], []
        for rep in range(a.repeats):  # interleaved: both renderers see the same load
            ours.append(all_cores(scene, settings, a.spp, 100 + rep, ref))
            dt, img = peer.render(a.spp, rep)
            theirs.append((W * H * a.spp / dt, relmse(img, ref)))
        m_ours = statistics.median(s for s, _ in ours)
        m_theirs = statistics.median(s for s, _ in theirs)
        out.update({
            "mitsuba": peer.version, "mitsuba_variant": "llvm_ad_rgb",
            "mitsuba_msamples_per_s": round(m_theirs / 1e6, 3),
            "mitsuba_relmse": float(f"{statistics.median(e for _, e in theirs):.4e}"),
            "tolfarm_over_mitsuba": round(m_ours / m_theirs, 3),
            "tolfarm_over_mitsuba_per_repeat": [round(o[0] / t[0], 3) for o, t in zip(ours, theirs)],
        })
    m_ours = statistics.median(s for s, _ in ours)
    out.update({
        "all_cores_msamples_per_s": round(m_ours / 1e6, 3),
        "all_cores_mrays_per_s": round(m_ours * singles[0]["rays_per_sample"] / 1e6, 3),
        "all_cores_relmse": float(f"{statistics.median(e for _, e in ours):.4e}") if ref is not None else None,
        "first_call_s": round(first_call, 3), "import_s": round(t0 - t_import, 3),
        "peak_rss_mb_tracer": round(peak_rss, 1),
        "loadavg_1min_start_end": [round(load0, 2), round(os.getloadavg()[0], 2)],
    })
    print(json.dumps(out))


if __name__ == "__main__":
    main()
