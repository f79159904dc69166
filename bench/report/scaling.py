"""Scaling: time per job through the farm with 1 and 2 workers, time against resolution and against
triangle count.

The farm is the real one: a redis-server on a free loopback port in a temporary folder, `python -m
service serve` and `python -m service worker --concurrency N` as child processes (the ones this
module starts, stopped by their handles); jobs go through the REST API and are timed from POST to
state `done`. Each worker configuration first renders warm-up jobs (numba cache load, Embree
build, every kind of task) that are not timed.
"""
from __future__ import annotations

import math
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time

import httpx
import numpy as np

from renderer.accel import Accel
from renderer.local import STAGES
from service.cli_farm import _stop_all  # workers and API first, Redis last

from . import curves, scenes

ROOT = scenes.ROOT
POLL_S = 0.25  # seconds between a farm job's status requests (Farm.job)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(pred, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what} not ready within {timeout:.0f} s")
        time.sleep(0.1)


class Farm:
    """redis-server + API on loopback; workers started and stopped per configuration."""

    def __init__(self):
        self.tmp = tempfile.mkdtemp(prefix="tolfarm-report-farm-")
        self.redis_port, self.api_port = _free_port(), _free_port()
        self.url = f"redis://127.0.0.1:{self.redis_port}/0"
        self.procs: list[subprocess.Popen] = []
        self.api = f"http://127.0.0.1:{self.api_port}"
        self.http = httpx.Client(base_url=self.api, timeout=30)

    def __enter__(self):
        exe = shutil.which("redis-server")
        if exe is None:
            raise RuntimeError("redis-server is not on PATH")
        self.procs.append(subprocess.Popen([exe, "--port", str(self.redis_port), "--bind", "127.0.0.1",
                                            "--dir", self.tmp, "--save", ""], stdout=subprocess.DEVNULL))
        self.procs.append(subprocess.Popen([sys.executable, "-m", "service", "serve", "--redis", self.url,
                                            "--port", str(self.api_port)], cwd=ROOT,
                                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        _wait(self._healthy, 60, "the API")
        return self

    def __exit__(self, *exc):
        self.http.close()
        _stop_all(self.procs)
        shutil.rmtree(self.tmp, ignore_errors=True)

    def _healthy(self) -> bool:
        try:
            return self.http.get("/healthz").status_code == 200
        except httpx.HTTPError:
            return False

    def job(self, body: dict, timeout: float = 1800) -> float:
        """Submit, wait for done; seconds from just before the POST to the job's own `finished`
        time (written by the worker that committed its last task, on this machine's clock), so
        the polling's interval does not enter the figure. The API is polled every POLL_S: at
        20 Hz its status requests took CPU from the workers (2 workers / local read 1.29x)."""
        t = time.time()
        r = self.http.post("/v1/jobs", json=body)
        if r.status_code >= 300:
            raise RuntimeError(f"POST /v1/jobs: {r.status_code} {r.text[:200]}")
        job_id = r.json()["id"]
        deadline = time.monotonic() + timeout
        while True:
            got = self.http.get(f"/v1/jobs/{job_id}").json()
            state = got["state"]
            if state == "done":
                return float(got["finished"]) - t
            if state in ("failed", "cancelled"):
                raise RuntimeError(f"farm job {job_id} ended {state}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"farm job {job_id} still {state} after {timeout:.0f} s")
            time.sleep(POLL_S)

    def workers(self, n: int) -> subprocess.Popen:
        p = subprocess.Popen([sys.executable, "-m", "service", "worker", "--redis", self.url,
                              "--concurrency", str(n)], cwd=ROOT,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self.procs.append(p)
        return p


def farm_scaling(scene_name: str, scale: float, tolerance: float, repeats: int,
                 worker_counts=(1, 2)) -> dict:
    """Median seconds per image_relmse job with 1 and 2 worker processes, and the same job local,
    each local run right after a run of the last worker count (its workers idle meanwhile), so
    the overhead compares jobs of the same minutes."""
    sc = scenes.load(scene_name, scale)
    body = {"scene": sc.doc, "tolerance": {"mode": "image_relmse", "value": tolerance}}
    cam = sc.doc["camera"]
    # every kind of task (pilot, scheduling, final, verification) once in each new worker process
    # before timing: a cold scheduling task loads the pooling and rate kernels (~0.15-1 s)
    warm = [{"scene": sc.doc, "spp": 4},
            *[{**body, "scene": {**sc.doc, "camera": {**cam, "width": 32, "height": 32}}, "seed": 1}] * 2]
    out = {"scene": scene_name, "size": list(sc.size), "tolerance": tolerance, "repeats": repeats, "workers": {}}
    curves.warm(sc)
    local = []
    with Farm() as farm:
        for n in worker_counts:
            p = farm.workers(n)
            for w in warm:
                farm.job(w)
            times = []
            for i in range(repeats):
                times.append(farm.job({**body, "seed": 11 + i}))
                if n == worker_counts[-1]:
                    local.append(curves.tolerance_run(sc, "image_relmse", tolerance, 11 + i)[1])
            out["workers"][str(n)] = {"median_s": statistics.median(times), "times": times}
            _stop_all([p])
            farm.procs.remove(p)
    out["local"] = {"median_s": statistics.median(local), "times": local}
    return out


def resolution_scaling(scene_name: str, sizes: list[int], probe_spp: int, tolerance: float, repeats: int,
                       two_runs_from: int = 1024, adapter=None) -> list[dict]:
    """Uniform and tolerance (image_relmse) renders of one scene at several square sizes, both
    aimed at relMSE `tolerance`: uniform at the spp that a probe_spp render at the smallest size
    expects to reach it (its relMSE x spp from its pixels' own variance, curves.spread_probe, as
    the reference cache sizes itself), the same spp at every size so
    that time against pixels is at fixed work per pixel. Each row's relMSE is measured from the
    spread of its runs (curves.relmse_from_spread; at 512^2 and up there is no reference), so
    every row runs at least twice; tolfarm runs only twice from `two_runs_from` pixels a side up
    (~19 s a run at 1024^2 here). Before the timed runs, one untimed run of each at the size,
    as Mitsuba's curves take one warm-up render: a process's first render at a new size grows its
    heap, and on this VM memory never touched before costs ~13-33 us a page (3-8 s a GiB against
    ~0.2 s a GiB reused; measured with numpy), which a long-lived worker pays once. Their times
    are kept (uniform_cold_s, tolfarm_cold_s) and shown beside the timed ones.

    adapter: a probed bench.report.mitsuba_adapter.MitsubaAdapter; where available, Mitsuba
    llvm_ad_rgb renders the same scene at the same size and spp as uniform (its child process:
    one warm-up render, then the runs back to back, after tolfarm's), its error from the spread
    of its runs with the same weights: whether tolfarm's lead over it holds at the sizes users
    render, not only at the headline's."""
    runs = max(2, repeats)
    spp = None
    rows = []
    for n in sizes:
        sc = scenes.load(scene_name, size=(n, n))
        curves.warm(sc)
        if spp is None:
            k = curves.spread_probe(sc, probe_spp, seed=5)
            spp = max(1, math.ceil(k / tolerance))
        uniform_cold = curves.uniform_render(sc, spp, 9)[1]
        tolfarm_cold = curves.tolerance_run(sc, "image_relmse", tolerance, 19)[1]
        uni = [curves.uniform_render(sc, spp, 10 + i) for i in range(runs)]
        tol = [curves.tolerance_run(sc, "image_relmse", tolerance, 20 + i)
               for i in range(runs if n < two_runs_from else 2)]
        u_img, t_img = [u[0] for u in uni], [r.out.image for r, _ in tol]
        rows.append({"size": n, "pixels": n * n, "uniform_spp": spp, "probe_relmse_x_spp": k,
                     "uniform_s": statistics.median(u[1] for u in uni), "uniform_times": [u[1] for u in uni],
                     "uniform_relmse": _spread_relmse(u_img, u_img + t_img),
                     "uniform_rays": statistics.median(u[2] for u in uni),
                     "tolfarm_s": statistics.median(t for _, t in tol), "tolfarm_times": [t for _, t in tol],
                     "tolfarm_relmse": _spread_relmse(t_img, u_img + t_img),
                     "uniform_cold_s": uniform_cold, "tolfarm_cold_s": tolfarm_cold, **_stages(tol),
                     **_llvm_runs(adapter, sc, spp, runs, u_img + t_img)})
    return rows


def _llvm_runs(adapter, sc, spp: int, runs: int, weights_from: list) -> dict:
    """The resolution row's Mitsuba llvm_ad_rgb columns ({} without Mitsuba; its failure is
    reported in the row, as the farm's is)."""
    if adapter is None or not adapter.available:
        return {}
    try:
        images, meta = adapter.runs(sc, "llvm_ad_rgb", spp, runs, seed=31)
    except Exception as exc:  # noqa: BLE001 (a child's failure is the report's to say, not to end it)
        return {"llvm_error": f"Mitsuba run failed: {exc}"}
    return {"llvm_spp": meta["spp"], "llvm_s": statistics.median(meta["times"]), "llvm_times": meta["times"],
            "llvm_cold_s": meta["cold_s"], "llvm_relmse": _spread_relmse(images, weights_from)}


def _stages(tol: list) -> dict:
    """Median seconds of each stage of the tolerance runs (renderer.local's times) and their rays:
    where the time goes when tolfarm is slower than uniform."""
    times = [r.summary["times_s"] for r, _ in tol]
    return {"tolfarm_stages_s": {k: statistics.median(t[k] for t in times) for k in STAGES},
            "tolfarm_pilot_rays": statistics.median(r.summary["pilot"]["rays"] for r, _ in tol),
            "tolfarm_final_rays": statistics.median(r.summary["final"]["rays"] for r, _ in tol)}


def _spread_relmse(images: list, weights_from: list) -> float:
    """relMSE of one of `images` from their spread, weighted by 1 / (m^2 + 1e-2) with m the mean
    of `weights_from` (runs of the same scene and size: near the converged image)."""
    m = np.mean(np.asarray(weights_from, np.float64), axis=0)
    ref = scenes.Reference(image=m, var=np.zeros_like(m), renderer="mean of the runs", seconds=0.0)
    return curves.relmse_from_spread(images, ref)


def triangle_scaling(scene_name: str, grid: list[int], scale: float, spp: int, repeats: int) -> list[dict]:
    """Uniform renders of the mountain with its heightfield at several grid sizes; Embree build time."""
    rows = []
    for g in grid:
        sc = scenes.load(scene_name, scale, heightfield_resolution=g)
        t = time.perf_counter()
        Accel(sc.compiled.vertices_f32)
        build = time.perf_counter() - t
        curves.warm(sc)
        uni = [curves.uniform_render(sc, spp, 30 + i) for i in range(repeats)]
        rows.append({"grid": g, "triangles": sc.compiled.n_triangles, "build_s": build,
                     "uniform_s": statistics.median(u[1] for u in uni), "uniform_times": [u[1] for u in uni],
                     "mrays_per_s": statistics.median(u[2] / u[1] for u in uni) / 1e6})
    return rows
