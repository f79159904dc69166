"""Numbers derived from the measurements: the headline table, the goals and why a goal is missed."""
from __future__ import annotations

import math

import numpy as np

from .curves import TARGET, time_to

KEYS = ("tolfarm", "uniform", "mitsuba_llvm", "mitsuba_scalar")


def headline(sc: dict) -> dict:
    """Per curve: time to relMSE 1e-3 and how it was read off; ratios; efficiency 1/(relMSE t)."""
    row = {"name": sc["name"], "size": sc["size"], "t": {}, "how": {}, "eff": {}}
    for k in KEYS:
        t, how = time_to(sc["curves"].get(k) or [])
        row["t"][k], row["how"][k] = t, how
        row["eff"][k] = 1.0 / (TARGET * t) if t else None
    t = row["t"]
    row["tol_over_uniform"] = t["tolfarm"] / t["uniform"] if t["tolfarm"] and t["uniform"] else None
    row["tol_over_llvm"] = t["tolfarm"] / t["mitsuba_llvm"] if t["tolfarm"] and t["mitsuba_llvm"] else None
    return row


def _nearest(points: list[dict]) -> dict | None:
    return min(points, key=lambda p: abs(p["e"] / TARGET - 1)) if points else None


def diagnosis(sc: dict) -> dict:
    """Why tolfarm is as fast as it is: raw throughput against Mitsuba, the pilot's share, and the
    efficiency of the final stage (the rates and the allocation) against uniform sampling.

    final_gain = (uniform relMSE x time) / (tolfarm relMSE x final-stage time), at the points
    nearest 1e-3: > 1 means the plan beats uniform sampling before the pilot is paid for."""
    W, H = sc["size"]
    out = {}
    u = _nearest(sc["curves"].get("uniform") or [])
    if u:
        out["uniform_msamples_s"] = W * H * u["x"] / u["t"] / 1e6
        out["uniform_mrays_s"] = out["uniform_msamples_s"] * u.get("rays_per_sample", 0)
        out["uniform_relmse_x_spp"] = u["e"] * u["x"]
    m = _nearest(sc["curves"].get("mitsuba_llvm") or [])
    if m:
        out["llvm_msamples_s"] = W * H * m["x"] / m["t"] / 1e6
        out["llvm_relmse_x_spp"] = m["e"] * m["x"]
    for key, curve in (("uniform", "uniform"), ("llvm", "mitsuba_llvm")):
        runs = [e * p["x"] for p in sc["curves"].get(curve) or [] for e in p["relmse"]]
        if runs:  # every run of every point: a heavy-tailed scene's one point is noisy
            out[f"{key}_relmse_x_spp_all"] = float(np.median(runs))
            out[f"{key}_runs"] = len(runs)
    t = _nearest(sc["curves"].get("tolfarm") or [])
    if t:
        out["pilot_share"] = t["pilot_share"]
        runs = t.get("runs") or []
        out["sched_share"] = (sorted(r["sched_s"] for r in runs)[len(runs) // 2] / t["t"]) if runs else 0.0
        # final_t: both rounds of the final stage (curves._tolfarm_point)
        out["tolfarm_point"] = {"tolerance": t["x"], "time": t["t"], "relmse": t["e"], "final_t": t["final_t"]}
        if u:
            out["final_gain"] = (u["e"] * u["t"]) / (t["e"] * t["final_t"])
            out["total_gain"] = (u["e"] * u["t"]) / (t["e"] * t["t"])
    return out


def why(sc: dict) -> str | None:
    """tolfarm/llvm time = (tolfarm/uniform time) x (uniform/llvm time), both from the headline;
    uniform/llvm = throughput factor (llvm samples/s over uniform's) x per-sample error factor
    (what is left: ~ uniform relMSE x spp over llvm's)."""
    d, h = diagnosis(sc), headline(sc)
    t = h["t"]
    if not (d.get("llvm_msamples_s") and d.get("uniform_msamples_s") and t["uniform"] and t["mitsuba_llvm"]
            and t["tolfarm"]):
        return None
    speed = d["llvm_msamples_s"] / d["uniform_msamples_s"]
    per = t["uniform"] / t["mitsuba_llvm"] / speed
    method = t["tolfarm"] / t["uniform"]
    measured = ""
    if d.get("uniform_relmse_x_spp_all") and d.get("llvm_relmse_x_spp_all"):
        per_all = d["uniform_relmse_x_spp_all"] / d["llvm_relmse_x_spp_all"]
        measured = (f" (measured directly, median relMSE x spp over all {d['uniform_runs']} uniform and "
                    f"{d['llvm_runs']} llvm runs: {per_all:.2f}; the rest is the noise of the curves)")
        per_cause = per_all
    else:
        per_cause = per
    causes = []
    if speed > 1.2:
        causes.append(f"raw throughput (Mitsuba traces {speed:.1f}x the camera samples per second)")
    if per_cause > 1.2:
        causes.append(f"tolfarm's uniform sampler has {per_cause:.1f}x Mitsuba's error per sample")
    elif per_cause < 0.8:
        causes.append(f"tolfarm's sampler has {1 / per_cause:.1f}x less error per sample than Mitsuba's (on a sky: "
                      "tolfarm samples the sun disc directly, Mitsuba's envmap sampling spends most samples on the sky)")
    if method > 1.2:
        fin = f"; final stage alone {1 / d['final_gain']:.2f}x uniform's" if d.get("final_gain") else ""
        causes.append(f"the method costs {method:.1f}x uniform's time at equal error (pilot "
                      f"{d.get('pilot_share', 0):.0%} and scheduling {d.get('sched_share', 0):.0%} of "
                      f"tolfarm's time{fin})")
    elif method < 0.83:
        causes.append(f"the method saves {1 / method:.1f}x against uniform")
    return (f"throughput {speed:.2f} x per-sample error {per:.2f}{measured} x method {method:.2f} = "
            f"{speed * per * method:.2f}; {'; '.join(causes) or 'no single factor dominates'}.")


def calibration_ratios(data: dict) -> list[tuple[str, str, float, float | None, float | None, float | None]]:
    """(scene, mode, requested, achieved / requested against the reference, the same from the
    runs' spread or None, share of pixels scored or None) for every tolerance run. image_relmse:
    relMSE over the tolerance (curves.relmse_from_spread). Pixel modes: the RMS error over the
    target, sqrt(q), on the pixels whose N the plan sized (calibration.pixel_mode_calibration)."""
    rows = []
    for sc in data.get("scenes", []):
        for p in sc["curves"].get("tolfarm") or []:
            spread = p.get("relmse_spread")
            rows.append((sc["name"], "image_relmse", p["x"], p["e"] / p["x"],
                         None if spread is None else spread / p["x"], None))
        for c in sc.get("pixel_modes", []):
            rows.append((sc["name"], c["mode"], c["requested"], _root(c.get("q_sized")),
                         _root(c.get("q_sized_spread")), c.get("sized_share")))
    return rows


def _root(q: float | None) -> float | None:
    """sqrt(q), 0 where the reference's noise made the estimate negative; None where not measured."""
    if q is None or not math.isfinite(q):
        return None
    return math.sqrt(max(q, 0.0))


def _band(rows, k: int | None) -> str:
    """'[lo, hi], m of n inside [0.8, 1.25]' over the rows' k-th ratio (None: the judged one, from
    the spread where the point has one, else against the reference)."""
    v = [(r[4] if r[4] is not None else r[3]) if k is None else r[k] for r in rows]
    v = [x for x in v if x is not None]
    if not v:
        return "not measured"
    inside = sum(0.8 <= x <= 1.25 for x in v)
    return f"[{min(v):.2f}, {max(v):.2f}], {inside} of {len(v)} inside [0.8, 1.25]"


# issue 6's goal 2: speed-up over tolfarm uniform at relMSE 1e-3 each scene must reach
SPEEDUP_GOALS = {"cornell": 1.5, "mountain_low": 3.0}


def model_note(c: dict | None, need: float) -> str:
    """What the variance model says this method could give on this scene (run.measure_scene's
    "model_gains", "ceiling" in older results; bench/efficiency_model.model_gains), so a missed
    goal 2 says whether tuning could meet it. Not a ceiling: the default planner's output
    (integer N, n_min, clamps) fed one pilot's statistics as exact, beside unclamped real-valued
    allocations of N; the largest is reported as the model's bound, itself optimistic (scored on
    the statistics it was made from) and limited to the plan's rates and rates 1."""
    if not c:
        return ""
    planner = c.get("planner_gain", c.get("ceiling_gain"))
    cont = c.get("continuous_gain")
    alloc = c["allocation_only_gain"]
    bound = max(x for x in (planner, cont, alloc) if x is not None)
    figs = ("unclamped real-valued N (N_p proportional to sqrt(V_p / (C_p (I_p^2 + eps)))) gives "
            + (f"{cont:.2f}x at the plan's rates and " if cont is not None else "") + f"{alloc:.2f}x at rates 1")
    verdict = (f" {'All three are' if cont is not None else 'Both are'} below the goal of {need:g}x: under this model no allocation of N, at the plan's rates "
               "or at rates 1, reaches it on this scene (other rates are not searched)." if bound < need else "")
    return (f" The default planner fed exact pilot statistics gives {planner:.2f}x uniform (a {c['truth_spp']}-sample "
            f"pilot's statistics taken as exact, integer N, n_min and clamps, the pilot free, counted in rays at "
            f"equal relMSE; bench/efficiency_model.py); {figs}. The model's bound is the largest, {bound:.2f}x "
            "(optimistic: each plan is scored on the statistics it was made from)." + verdict)


def goals(data: dict) -> list[str]:
    """One line per goal of issue 6, with the numbers."""
    lines = []
    heads = {sc["name"]: headline(sc) for sc in data.get("scenes", [])}
    if not data.get("mitsuba", {}).get("available"):
        lines.append(f"1. tolfarm vs Mitsuba 3 llvm_ad_rgb: **not measured** ({data.get('mitsuba', {}).get('reason')}).")
    else:
        parts = []
        for n, h in heads.items():
            r = h["tol_over_llvm"]
            parts.append(f"{n} {r:.2f}x the time" if r else f"{n} n/a")
        met = [n for n, h in heads.items() if h["tol_over_llvm"] and h["tol_over_llvm"] < 1]
        verdict = "met on every scene" if heads and len(met) == len(heads) else (
            f"met on {len(met)} of {len(heads)} scenes ({', '.join(met) or 'none'})")
        lines.append(f"1. tolfarm faster than Mitsuba 3 llvm_ad_rgb to relMSE 1e-3: **{verdict}**; "
                     f"tolfarm / Mitsuba time: {'; '.join(parts)}. Why, per scene (tolfarm / llvm time = "
                     "throughput factor x per-sample error factor x method factor):")
        for sc in data.get("scenes", []):
            w = why(sc)
            if w:
                lines.append(f"   - {sc['name']}: {w}")
    by_name = {sc["name"]: sc for sc in data.get("scenes", [])}
    for name, need in SPEEDUP_GOALS.items():
        h = heads.get(name)
        if h and h["tol_over_uniform"]:
            s = 1 / h["tol_over_uniform"]
            line = (f"2. {name}: speed-up over tolfarm uniform = uniform time / tolfarm time = {s:.2f}x "
                    f"(goal >= {need}x): **{'met' if s >= need else 'not met'}**.")
        else:
            reason = h["how"]["tolfarm"] if h else "scene not in this run"
            line = f"2. {name}: no time to 1e-3 for both curves ({reason})."
        sc = by_name.get(name, {})
        lines.append(line + model_note(sc.get("model_gains") or sc.get("ceiling"), need))
    cal = calibration_ratios(data)
    if cal:
        judged = [r[4] if r[4] is not None else r[3] for r in cal]
        ok = all(x is not None and 0.8 <= x <= 1.25 for x in judged)
        rel = [r for r in cal if r[1] == "image_relmse"]
        pix = [r for r in cal if r[1] != "image_relmse"]
        line = (f"3. Calibration, achieved / requested error over the tolerance sweep, judged from the spread "
                f"of each point's independent runs (unbiased and blind to the reference's own noise; bias is "
                f"tested apart, by the z-tests; against the reference where a point has one run): "
                f"image_relmse {_band(rel, None)}")
        if pix:
            line += (f"; pixel modes (RMS error over the target on the pixels whose N the plan sized) "
                     f"{_band(pix, None)}")
        line += (f": **{'met' if ok else 'not met'}**. Against the reference: image_relmse "
                 f"{_band(rel, 3)}" + (f"; pixel modes {_band(pix, 3)}" if pix else ""))
        lines.append(line + ".")
    return lines
