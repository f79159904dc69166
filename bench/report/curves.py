"""Error against wall time: tolfarm uniform, tolfarm to a tolerance, Mitsuba 3; calibration and cost.

Every point is `repeats` renders with different seeds, in this process on every core; a point's
time is the median of its wall times and its error the median of its errors. tolfarm's time to a
tolerance includes the pilot and the scheduling step (renderer.local.render_to_tolerance); uniform
is renderer.tasks.run_tasks over uniform tiles (rates=None: classic roulette from rr_depth).
"""
from __future__ import annotations

import statistics
import time
from typing import Callable

import numpy as np

from renderer.accel import get_accel
from renderer.budget import Tolerance
from renderer.job import JobSettings
from renderer.local import render_to_tolerance
from renderer.tasks import run_tasks, uniform_tasks

from .scenes import RELMSE_EPS, Reference, relmse, rmse, tile_for, uniform_sums

TARGET = 1e-3  # the headline relMSE


def _point(x, times, errs, rms, **extra) -> dict:
    return {"x": x, "times": times, "relmse": errs, "rmse": rms, "t": statistics.median(times),
            "e": statistics.median(errs), "r": statistics.median(rms), **extra}


def job_settings(scene, mode: str, value: float) -> JobSettings:
    """The renderer's default job settings, pilot tiles as the uniform renders cut theirs. The
    final tasks are the renderer's own size too: it cuts at least JobSettings.min_tasks of them,
    so a small image is not one task on one core. (The report used to shrink them with the pixel
    count as well, which cut gap_room's 32^2 final stage into ~350 tasks where 32 do: 11.6
    against 12.4 M rays/s, 4 seeds each, same run.)"""
    return JobSettings(tolerance=Tolerance(mode=mode, value=value), tile=tile_for(scene))


def uniform_render(scene, spp: int, seed: int) -> tuple[np.ndarray, float, int]:
    """(H, W, 3) image, wall seconds, rays."""
    W, H = scene.size
    t = time.perf_counter()
    sums = uniform_sums(scene, spp, seed)
    dt = time.perf_counter() - t
    return sums.image().reshape(H, W, 3), dt, int(sums.rays.sum())


_warm_kernels: list[bool] = []


def warm(scene) -> float:
    """Build the Embree BVH and load the numba kernels outside any timing; returns the seconds."""
    t = time.perf_counter()
    get_accel(scene.compiled)
    W, H = scene.size
    run_tasks(scene.compiled, uniform_tasks(W, H, 1)[:2], 0, scene.trace)
    if not _warm_kernels:  # the pilot/final kernels are shared by every scene: load them once
        job = JobSettings(tolerance=Tolerance(mode="image_relmse", value=0.5))
        render_to_tolerance(scene.compiled, job, seed=1, trace=scene.trace)
        _warm_kernels.append(True)
    return time.perf_counter() - t


def spp_for(k: float, targets: list[float], lo: int = 1) -> list[int]:
    """Camera samples per pixel expected to reach each relMSE target, given relMSE x spp = k."""
    out = sorted({max(lo, int(round(k / t))) for t in targets})
    return out if len(out) > 1 else [out[0], 2 * out[0]]


def uniform_probe(scene, ref: Reference, spp: int) -> float:
    """relMSE x spp of tolfarm uniform from one render (sizes the sweep)."""
    img, _, _ = uniform_render(scene, spp, 4242)
    return max(relmse(img, ref), 1e-9) * spp


def spread_probe(scene, spp: int, seed: int = 4243) -> float:
    """relMSE x spp of tolfarm uniform without a reference: each pixel's own per-sample variance
    over its value^2 + eps (before a reference exists, to choose how quiet it must be)."""
    sums = uniform_sums(scene, spp, seed)
    return float(np.mean(sums.variance_rgb() / (sums.image() ** 2 + RELMSE_EPS)))


EXTEND_TO = 8e-4  # a sweep that never reaches 1e-3 gets up to MAX_EXTRA points aimed here
MAX_EXTRA = 2


def _next(pts: list[dict], error_falls_with_x: bool = True) -> float | None:
    """The x aimed at EXTEND_TO, scaled from the point of lowest error, if 1e-3 is not reached:
    a sample count (error ~ 1 / x) or, with error_falls_with_x=False, a requested tolerance
    (error ~ x; scaling it like a sample count loosened gap_room's tolerance instead)."""
    best = min(pts, key=lambda p: p["e"])
    if best["e"] <= TARGET or best["e"] <= 0:
        return None
    if error_falls_with_x:
        return best["x"] * best["e"] / EXTEND_TO
    return best["x"] * EXTEND_TO / best["e"]


def _uniform_run(scene, ref: Reference, spp: int, rep: int) -> dict:
    img, dt, rays = uniform_render(scene, spp, 1000 * spp + rep)
    return {"t": dt, "e": relmse(img, ref), "r": rmse(img, ref), "rays": rays}


def _uniform_point(scene, spp: int, runs: list[dict]) -> dict:
    W, H = scene.size
    return _point(spp, [r["t"] for r in runs], [r["e"] for r in runs], [r["r"] for r in runs],
                  rays_per_sample=runs[-1]["rays"] / (W * H * spp))


def tolerance_run(scene, mode: str, value: float, seed: int):
    job = job_settings(scene, mode, value)
    t = time.perf_counter()
    res = render_to_tolerance(scene.compiled, job, seed=seed, trace=scene.trace)
    return res, time.perf_counter() - t


def _tolfarm_run(scene, ref: Reference, tol: float, rep: int) -> dict:
    res, dt = tolerance_run(scene, "image_relmse", tol, 5000 + 97 * rep + int(1 / tol))
    s = res.summary
    return {"t": dt, "e": relmse(res.out.image, ref), "r": rmse(res.out.image, ref), "result": res,
            "extra": {"pilot_s": s["times_s"]["pilot"], "final_s": s["times_s"]["final"],
                      "verify_s": s["times_s"]["verify"], "verify": s.get("verify"),
                      "sched_s": s["times_s"]["scheduling"], "predicted": s["tolerance"]["predicted_error"],
                      "pilot_samples": s["pilot"]["camera_samples"], "pilot_rays": s["pilot"]["rays"],
                      "final_samples": s["final"]["camera_samples"], "final_rays": s["final"]["rays"],
                      "levels": s["levels"]}}


def _tolfarm_point(tol: float, runs: list[dict], ref: Reference) -> dict:
    times, extra = [r["t"] for r in runs], [r["extra"] for r in runs]
    return _point(tol, times, [r["e"] for r in runs], [r["r"] for r in runs], runs=extra,
                  relmse_spread=relmse_from_spread([r["result"].out.image for r in runs], ref),
                  pilot_share=statistics.median(e["pilot_s"] / t for e, t in zip(extra, times)),
                  final_t=statistics.median(e["final_s"] + e["verify_s"] for e in extra))


def paired_curves(scene, ref: Reference, spps: list[int], tolerances: list[float], repeats: int,
                  peer: Callable[[int], dict] | None = None) -> tuple[list[dict], list[dict], dict, list[dict]]:
    """The uniform sweep and the image_relmse sweep, measured interleaved: repeat k of every
    uniform point and of every tolerance runs before repeat k + 1 of any, so a change of the
    machine's load over the minutes of the sweep falls on both curves alike and their ratio (the
    headline's tolfarm / uniform) is measured in the same minutes. peer(k), if given, runs repeat
    k of the peer's sweep (Mitsuba llvm) right after, so tolfarm / llvm is measured in the same
    minutes too. Then, for a curve that did not reach 1e-3, up to MAX_EXTRA more points, each
    point's repeats back to back.

    Returns (uniform points, tolfarm points, keep, peer sweeps): keep is the last run at the
    tolerance nearest TARGET ({"result": LocalResult, "tolerance": t}, for the variance
    calibration and the cost figures), {} without tolerances; peer sweeps are peer's answers in
    repeat order ([] without a peer)."""
    u_runs = {spp: [] for spp in spps}
    t_runs = {tol: [] for tol in tolerances}
    peer_sweeps: list[dict] = []
    for rep in range(repeats):
        for spp in spps:
            u_runs[spp].append(_uniform_run(scene, ref, spp, rep))
        for tol in tolerances:
            t_runs[tol].append(_tolfarm_run(scene, ref, tol, rep))
        if peer is not None:
            peer_sweeps.append(peer(rep))
    upts = [_uniform_point(scene, spp, runs) for spp, runs in u_runs.items()]
    tpts = [_tolfarm_point(tol, runs, ref) for tol, runs in t_runs.items()]
    for _ in range(MAX_EXTRA if upts else 0):
        if not (nxt := _next(upts)):
            break
        spp = int(round(nxt))
        upts.append(_uniform_point(scene, spp, [_uniform_run(scene, ref, spp, r) for r in range(repeats)]))
    for _ in range(MAX_EXTRA if tpts else 0):
        if not (nxt := _next(tpts, error_falls_with_x=False)):
            break
        tol = float(f"{nxt:.2g}")
        t_runs[tol] = [_tolfarm_run(scene, ref, tol, r) for r in range(repeats)]
        tpts.append(_tolfarm_point(tol, t_runs[tol], ref))
    keep = {}
    if tolerances:
        near = min(tolerances, key=lambda v: abs(np.log(v / TARGET)))
        keep = {"result": t_runs[near][-1]["result"], "tolerance": near}
    return upts, tpts, keep, peer_sweeps


def relmse_from_spread(images: list[np.ndarray], ref: Reference) -> float | None:
    """relMSE of one run estimated from the spread of independent runs (seeds) alone, without the
    reference's noise: mean over pixels and channels of their variance across runs (ddof 1) over
    ref^2 + 1e-2. Unbiased for the achieved relMSE as long as the renderer is (the z-tests), and
    far more precise than the difference to a reference whose own noise is near the tolerance
    (gap_room: 6144 spp, noise relMSE 1.7e-3, tolerances 4e-3 .. 5e-4). None below 2 runs."""
    if len(images) < 2:
        return None
    var = np.var(np.asarray(images, np.float64), axis=0, ddof=1)
    return float(np.mean(var / (ref.image ** 2 + RELMSE_EPS)))


def cost_of_method(res, tol: float, uniform_rays_per_sample: float) -> dict:
    """Pilot share (of the run's wall time, as everywhere in the report), rays per camera sample
    per stage, distributions of rates and samples."""
    s = res.summary
    rates = res.out.rates.reshape(-1, res.out.rates.shape[2])
    hist = {}
    for i in range(rates.shape[1]):
        lr = np.log2(np.clip(rates[:, i], 1 / 64, 64))
        c, e = np.histogram(lr, bins=48, range=(-6, 6))
        hist[f"r{i + 1}"] = {"counts": c.tolist(), "edges": e.tolist(), "median": float(np.median(rates[:, i])),
                             "split": float(np.mean(rates[:, i] > 1)), "roulette": float(np.mean(rates[:, i] < 1))}
    n = res.out.samples.ravel()
    c, e = np.histogram(np.log2(np.maximum(n, 1)), bins=40)
    return {"tolerance": tol, "pilot_share": s["times_s"]["pilot"] / s["times_s"]["total"], "times_s": s["times_s"],
            "rays_per_sample": {"uniform": uniform_rays_per_sample,
                                "pilot": s["pilot"]["rays"] / max(s["pilot"]["camera_samples"], 1),
                                "final": s["final"]["rays"] / max(s["final"]["camera_samples"], 1)},
            "levels": s["levels"], "rates": hist, "clamps": s["clamps"],
            "samples": {"mean": float(n.mean()), "median": float(np.median(n)), "max": int(n.max()),
                        "counts": c.tolist(), "edges": e.tolist()}}


def mitsuba_spps(adapter, scene, ref: Reference, variant: str, targets: list[float], probe_spp: int
                 ) -> tuple[float, list[int]]:
    """(relMSE x spp of one probe render, the spp expected to hit `targets`)."""
    probe = adapter.sweep(scene, variant, [probe_spp], 1, ref, seed=77)
    k = max(probe["points"][0]["relmse"][0], 1e-9) * probe_spp
    return k, spp_for(k, targets)


def mitsuba_curve(adapter, scene, ref: Reference, variant: str, targets: list[float], repeats: int,
                  probe_spp: int, sweeps: list[dict] | None = None, k: float | None = None) -> dict:
    """The peer's curve: the sweep at the spp expected to hit `targets` (probed first), or the
    given `sweeps` (one repeat each, measured interleaved with tolfarm's curves, and their
    probe's k); then points added back to back while the curve misses 1e-3."""
    interleaved = bool(sweeps)
    if not interleaved:
        k, spps = mitsuba_spps(adapter, scene, ref, variant, targets, probe_spp)
        sweeps = [adapter.sweep(scene, variant, spps, repeats, ref, seed=1)]
    pts = _sweep_points(sweeps)
    for _ in range(MAX_EXTRA):
        nxt = _next(pts)
        if not nxt:
            break
        pts += _sweep_points([adapter.sweep(scene, variant, [int(round(nxt))], repeats, ref, seed=2)])
    meta = {k2: sweeps[0][k2] for k2 in ("threads", "load_s", "cold_s", "rfilter", "mitsuba", "drjit", "libllvm")}
    return {"points": pts, "meta": meta, "k_probe": k, "interleaved": interleaved}


def _sweep_points(sweeps: list[dict]) -> list[dict]:
    """One curve point per spp from the peer's sweeps: the runs of every sweep at that spp
    together, in the order the spp first appear."""
    by_spp: dict[int, list[dict]] = {}
    for sw in sweeps:
        for p in sw["points"]:
            by_spp.setdefault(p["spp"], []).append(p)
    return [_point(spp, [t for p in ps for t in p["times"]], [e for p in ps for e in p["relmse"]],
                   [r for p in ps for r in p["rmse"]]) for spp, ps in by_spp.items()]


def linear_fit(points: list[dict]) -> tuple[float, float] | None:
    """(a, b) of the least-squares line t = a + b x through the points' median times: b is the
    seconds per camera sample per pixel, a the fixed seconds per render. Throughput read off one
    point counts its share of a as sampling: a 50 ms uniform render of a mountain is ~10 ms fixed
    cost, a 1.2 s Mitsuba one is not. Residuals are relative (weights 1 / t), so the longest
    render does not set the line alone, and a >= 0: Mitsuba's seconds per sample grow a little with
    spp (radiosity box 7.1 -> 8.0 ms per spp from 93 to 463), which an unweighted free line read
    as a negative fixed cost (-0.17 s on gap_room); where the free intercept is negative the line
    through 0 is taken (a = 0: no fixed cost measurable). None without two distinct x or with b <= 0."""
    x = np.array([p["x"] for p in points], float)
    t = np.array([p["t"] for p in points], float)
    if len(set(x.tolist())) < 2 or np.any(t <= 0):
        return None
    w = 1.0 / t
    b, a = np.polyfit(x, t, 1, w=w)
    if a < 0:
        a, b = 0.0, float(np.sum(w * w * x * t) / np.sum(w * w * x * x))
    return (float(a), float(b)) if b > 0 else None


def repeat_curves(points: list[dict]) -> list[list[dict]]:
    """The curve as each repeat saw it: curve r holds the r-th run of every point. Runs pair
    across curves by this index (paired_curves runs repeat r of every curve, the peer's
    included, before repeat r + 1 of any)."""
    n = min((len(p.get("times") or ()) for p in points), default=0)
    return [[{"x": p["x"], "t": p["times"][r], "e": p["relmse"][r]} for p in points] for r in range(n)]


def time_to(points: list[dict], target: float = TARGET) -> tuple[float | None, str]:
    """Wall time at relMSE = target, log-log interpolation between the medians of the two points
    that bracket it ("interpolated"), else along the nearest two points ("extrapolated")."""
    pts = sorted((p for p in points if p["e"] > 0 and p["t"] > 0), key=lambda p: p["t"])
    if len(pts) < 2:
        return None, "too few points"
    le, lt = np.log([p["e"] for p in pts]), np.log([p["t"] for p in pts])
    lg = np.log(target)
    for i in range(len(pts) - 1):
        if (le[i] - lg) * (le[i + 1] - lg) <= 0 and le[i] != le[i + 1]:
            f = (lg - le[i]) / (le[i + 1] - le[i])
            return float(np.exp(lt[i] + f * (lt[i + 1] - lt[i]))), "interpolated"
    beyond = lg < le[-1]  # below the last point's error (else above the first one's)
    i = len(pts) - 2 if beyond else 0
    near = le[-1] if beyond else le[0]
    if le[i] == le[i + 1] or abs(lg - near) > np.log(3.0) or (le[i + 1] - le[i]) * (lt[i + 1] - lt[i]) >= 0:
        return None, "not reached (error not falling towards 1e-3 within the sweep)"
    f = (lg - le[i]) / (le[i + 1] - le[i])
    return float(np.exp(lt[i] + f * (lt[i + 1] - lt[i]))), "extrapolated"
