"""Numbers derived from the measurements: the headline table, the goals and why a goal is missed."""
from __future__ import annotations

import math
import statistics

from . import oracle as oracle_run
from .curves import TARGET, linear_fit, repeat_curves, time_to

KEYS = ("tolfarm", "uniform", "mitsuba_llvm", "mitsuba_scalar")


def pct(x: float) -> str:
    """A share as a percentage, never rounded to 0% when it is not: one decimal below 1% (a 0.5%
    pilot), two significant digits below 0.1%."""
    if x == 0 or abs(x) >= 0.01:
        return f"{x:.0%}"
    return f"{x:.1%}" if abs(x) >= 0.001 else f"{100 * x:.2g}%"


def ratio_range(num: list[dict], den: list[dict], target: float = TARGET) -> tuple[float, float, int] | None:
    """(min, max, n) over repeats of time_to(num) / time_to(den) at relMSE `target`, each curve read
    off the r-th run of its points (curves.repeat_curves); None below two pairs."""
    rs = []
    for a, b in zip(repeat_curves(num), repeat_curves(den)):
        ta, tb = time_to(a, target)[0], time_to(b, target)[0]
        if ta and tb:
            rs.append(ta / tb)
    return (min(rs), max(rs), len(rs)) if len(rs) >= 2 else None


def headline(sc: dict, target: float = TARGET) -> dict:
    """Per curve: time to relMSE `target` (the headline's 1e-3 by default) and how it was read off;
    ratios and their min-max over the repeats; efficiency 1/(relMSE t) there (so 1 / (target t))."""
    row = {"name": sc["name"], "size": sc["size"], "target": target, "t": {}, "how": {}, "eff": {}}
    cv = {k: sc["curves"].get(k) or [] for k in KEYS}
    for k in KEYS:
        t, how = time_to(cv[k], target)
        row["t"][k], row["how"][k] = t, how
        row["eff"][k] = 1.0 / (target * t) if t else None
    t = row["t"]
    for other, key in (("uniform", "tol_over_uniform"), ("mitsuba_llvm", "tol_over_llvm")):
        row[key] = t["tolfarm"] / t[other] if t["tolfarm"] and t[other] else None
        row[key + "_range"] = ratio_range(cv["tolfarm"], cv[other], target)
    return row


def deep(sc: dict) -> dict | None:
    """The headline at the scene's deeper target (run.Config.deep_target), for the scenes whose
    sweeps reach it; None elsewhere."""
    return headline(sc, sc["deep_target"]) if sc.get("deep_target") else None


def with_range(x: float, rg: tuple[float, float, int] | None) -> str:
    """'0.813 (0.753-0.833)': a ratio of the medians' times and the min-max of the per-repeat ratios
    (ratio_range; the first need not lie inside the second), 3 significant digits."""
    return f"{x:#.3g}" + (f" ({rg[0]:#.3g}-{rg[1]:#.3g})" if rg else "")


def _nearest(points: list[dict]) -> dict | None:
    return min(points, key=lambda p: abs(p["e"] / TARGET - 1)) if points else None


def _throughput(points: list[dict], pixels: int) -> dict | None:
    """Camera samples per second from the slope of time against spp (curves.linear_fit), the
    fit's fixed seconds per render, and the median relMSE x spp over every run of every point
    (a heavy-tailed scene's one point is noisy)."""
    fit = linear_fit(points)
    if fit is None:
        return None
    a, b = fit
    k = statistics.median(e * p["x"] for p in points for e in p["relmse"])
    if k <= 0:
        return None
    rays = [p["rays_per_sample"] for p in points if p.get("rays_per_sample")]
    return {"msamples_s": pixels / b / 1e6, "fixed_s": a, "s_per_spp": b, "relmse_x_spp": k,
            "runs": sum(len(p["relmse"]) for p in points),
            "rays_per_sample": statistics.median(rays) if rays else None,
            # the fit's time at 1e-3: spp = k / 1e-3
            "fit_t": a + b * k / TARGET}


def diagnosis(sc: dict) -> dict:
    """Why tolfarm is as fast as it is: raw throughput against Mitsuba, the pilot's share, and the
    efficiency of the final stage (the rates and the allocation) against uniform sampling.

    Gains are uniform's time to relMSE 1e-3 over tolfarm's (total_gain: the headline's, pilot and
    scheduling included; final_gain: tolfarm's final stage alone, its time to 1e-3 read off the
    same way from each point's final-stage time), > 1: tolfarm faster."""
    W, H = sc["size"]
    out = {}
    for key, curve in (("uniform", "uniform"), ("llvm", "mitsuba_llvm")):
        th = _throughput(sc["curves"].get(curve) or [], W * H)
        if th:
            out[key] = th
    t = _nearest(sc["curves"].get("tolfarm") or [])
    if t:
        runs = t.get("runs") or []
        # one definition of a stage's share everywhere: its seconds over the run's wall time
        share = (lambda key: statistics.median(r[key] / w for r, w in zip(runs, t["times"]))) if runs else None
        out["pilot_share"] = share("pilot_s") if share else t["pilot_share"]
        out["sched_share"] = share("sched_s") if share else 0.0
        if runs:
            out["fixed_s"] = statistics.median(r["pilot_s"] + r["sched_s"] for r in runs)
            out["fixed_share"] = statistics.median((r["pilot_s"] + r["sched_s"]) / w for r, w in zip(runs, t["times"]))
        pilots = {r.get("pilot_samples") for p in sc["curves"]["tolfarm"] for r in p.get("runs") or []}
        if len(pilots) == 1 and None not in pilots:  # measured, not assumed: the pilot the tolerance did not size
            out["pilot_spp"] = pilots.pop() / (W * H)
        out["tolfarm_point"] = {"tolerance": t["x"], "time": t["t"], "relmse": t["e"], "final_t": t["final_t"]}
    tu, _ = time_to(sc["curves"].get("uniform") or [])
    tt, _ = time_to(sc["curves"].get("tolfarm") or [])
    # final_t: both rounds of the final stage (curves._tolfarm_point)
    tf, _ = time_to([{"t": p["final_t"], "e": p["e"]} for p in sc["curves"].get("tolfarm") or [] if p.get("final_t")])
    if tu and tt:
        out["total_gain"] = tu / tt
    if tu and tf:
        out["final_gain"] = tu / tf
    return out


def latency_note(d: dict, t_uniform: float | None) -> str:
    """Where the data shows it, that tolfarm's time is mostly fixed latency: pilot + scheduling
    over half of its wall time, or as long as half of uniform's whole time to 1e-3 (diagnosis)."""
    if "fixed_s" not in d:
        return ""
    share, fixed = d["fixed_share"], d["fixed_s"]
    of_u = fixed / t_uniform if t_uniform else 0.0
    if share <= 0.5 and of_u <= 0.5:
        return ""
    same = (f", the pilot the same {d['pilot_spp']:.3g} camera samples per pixel at every tolerance of the sweep"
            if d.get("pilot_spp") else "")
    return (f"fixed latency: pilot + scheduling take {fixed:.3g} s of tolfarm's {d['tolfarm_point']['time']:.3g} s "
            f"({pct(share)}{', most of it' if share > 0.5 else ''}; {of_u:.2f}x uniform's whole time to 1e-3){same}")


def why(sc: dict) -> str | None:
    """tolfarm/llvm time at 1e-3 = throughput x per-sample error x fixed cost x residual x method:
    throughput = uniform's seconds per spp over llvm's (the slopes of time against spp), per-sample
    error = uniform's median relMSE x spp over llvm's, fixed cost = how much the fits' intercepts
    lengthen uniform's time to 1e-3 against llvm's, residual = the headline's uniform / llvm time
    over the fits' (what the fitted lines miss: not measured on its own), method = tolfarm /
    uniform time. Every cause named is one of these measured factors, none is assumed."""
    d, h = diagnosis(sc), headline(sc)
    t = h["t"]
    u, m = d.get("uniform"), d.get("llvm")
    if not (u and m and t["uniform"] and t["mitsuba_llvm"] and t["tolfarm"]):
        return None
    speed = u["s_per_spp"] / m["s_per_spp"]
    per = u["relmse_x_spp"] / m["relmse_x_spp"]
    fixed = (u["fit_t"] / (u["fit_t"] - u["fixed_s"])) / (m["fit_t"] / (m["fit_t"] - m["fixed_s"]))
    resid = (t["uniform"] / t["mitsuba_llvm"]) / (speed * per * fixed)
    method = t["tolfarm"] / t["uniform"]
    causes = []
    if speed < 1 / 1.2:
        causes.append(f"tolfarm uniform traces {1 / speed:.1f}x Mitsuba's camera samples per second")
    elif speed > 1.2:
        causes.append(f"Mitsuba traces {speed:.1f}x tolfarm uniform's camera samples per second")
    if per > 1.2:
        causes.append(f"tolfarm's uniform sampler has {per:.1f}x Mitsuba's relMSE x spp")
    elif per < 0.8:
        causes.append(f"tolfarm's uniform sampler has {1 / per:.1f}x less relMSE x spp than Mitsuba's "
                      "(measured; what in the two renderers' sampling makes it is not)")
    if not 0.8 <= fixed <= 1.25:
        causes.append(f"fixed cost per render: uniform's fitted {u['fixed_s']:.3g} s of its {u['fit_t']:.3g} s "
                      f"to 1e-3, Mitsuba's {m['fixed_s']:.3g} s of {m['fit_t']:.3g} s")
    if not 0.8 <= resid <= 1.25:
        causes.append(f"a residual of {resid:.2f} that the measured factors do not explain")
    if method > 1.2:
        fin = (f"; its final stage alone reaches 1e-3 in {1 / d['final_gain']:.2f}x uniform's time"
               if d.get("final_gain") else "")
        latency = latency_note(d, t["uniform"])
        causes.append(f"the method takes {method:.1f}x uniform's time to 1e-3 (pilot {pct(d.get('pilot_share', 0))} "
                      f"and scheduling {pct(d.get('sched_share', 0))} of tolfarm's wall time at the tolerance nearest "
                      f"1e-3{fin}{'; ' + latency if latency else ''})")
    elif method < 0.83:
        causes.append(f"the method saves {1 / method:.1f}x against uniform")
    return (f"throughput {speed:#.3g} (slopes of time against spp: uniform {u['msamples_s']:.3g}, llvm "
            f"{m['msamples_s']:.3g} M camera samples/s) x per-sample error {per:#.3g} (median relMSE x spp over "
            f"all {u['runs']} uniform and {m['runs']} llvm runs) x fixed cost {fixed:#.3g} (the fits' intercepts) "
            f"x residual {resid:#.3g} (what the fitted lines miss) x method {method:#.3g} = "
            f"{speed * per * fixed * resid * method:#.3g}; "
            f"{'; '.join(causes) or 'every factor within 20% of 1'}.")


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


# issue 6's goal 3: achieved / requested error inside this band
BAND = (0.8, 1.25)


def in_band(x: float) -> bool:
    return BAND[0] <= x <= BAND[1]


def judged(row) -> float | None:
    """The ratio goal 3 judges a calibration_ratios row by: from the runs' spread where the point
    has one, else against the reference."""
    return row[4] if row[4] is not None else row[3]


def _band(rows, k: int | None) -> str:
    """'[lo, hi], m of n inside [0.8, 1.25]' over the rows' k-th ratio (None: the judged one)."""
    v = [judged(r) if k is None else r[k] for r in rows]
    v = [x for x in v if x is not None]
    if not v:
        return "not measured"
    return f"[{min(v):.2f}, {max(v):.2f}], {sum(map(in_band, v))} of {len(v)} inside [{BAND[0]}, {BAND[1]}]"


# issue 6's goal 2: speed-up over tolfarm uniform at relMSE 1e-3 each scene must reach
SPEEDUP_GOALS = {"cornell": 1.5, "mountain_low": 3.0}


def model_note(c: dict | None, need: float) -> str:
    """What the variance model says this method could give on this scene (run.measure_scene's
    "model_gains", "ceiling" in older results; bench/efficiency_model.model_gains), so a missed
    goal 2 says whether tuning could meet it: the default planner's output (integer N, n_min,
    clamps) fed one pilot's statistics as exact, beside real-valued allocations of N at the plan's
    rates, at rates 1 and, where measured, at the rates minimising Var x C per pixel, which bound
    every choice of rates and N under the model; the largest is the model's bound, itself
    optimistic (scored on the statistics it was made from)."""
    if not c:
        return ""
    planner = c.get("planner_gain", c.get("ceiling_gain"))
    cont, alloc, opt = c.get("continuous_gain"), c["allocation_only_gain"], c.get("optimal_rates_gain")
    bound = max(x for x in (planner, cont, alloc, opt) if x is not None)
    figs = ("real-valued, unclamped N (N_p proportional to sqrt(V_p / (C_p (I_p^2 + eps)))) gives "
            + (f"{cont:.2f}x at the plan's rates, " if cont is not None else "") + f"{alloc:.2f}x at rates 1"
            + (f" and {opt:.2f}x at the rates minimising Var[F] x C in every pixel (within the rate clamps, "
               "the first level's searched on a grid for its stratified children; the allocation's total cost, "
               "(sum_p sqrt(w_p V_p C_p))^2 / tau, rests on that product, so no rates do better up to that "
               "search)" if opt is not None else ""))
    if bound >= need:
        verdict = ""
    elif opt is not None:
        verdict = (f" All are below the goal of {need:g}x: under this model no choice of rates and N reaches it on "
                   "this scene.")
    else:
        verdict = (f" All are below the goal of {need:g}x: under this model no allocation of N, at the plan's "
                   "rates or at rates 1, reaches it on this scene (other rates not measured in this run).")
    return (f" The default planner fed exact pilot statistics gives {planner:.2f}x uniform (a {c['truth_spp']}-sample "
            f"pilot's statistics taken as exact, integer N, n_min and clamps, the pilot free, counted in rays at "
            f"equal relMSE; bench/efficiency_model.py); {figs}. The model's bound is the largest, {bound:.2f}x "
            "(optimistic: each plan is scored on the statistics it was made from)." + verdict + held_out_note(c))


def held_out_note(c: dict) -> str:
    """The model's figures scored on an independent big pilot (model_gains' held_out_*), and which
    of a small pilot's statistics its plan loses most by (its "swaps"); "" for older results."""
    if "held_out_planner_gain" not in c:
        return ""
    out = (f" Scored instead on an independent {c['truth_spp']}-sample pilot's statistics (no longer optimistic): "
           f"the planner's plan {c['held_out_planner_gain']:.2f}x, the per-pixel optimal rates "
           f"{c['held_out_optimal_gain']:.2f}x.")
    sw = c.get("swaps") or {}
    if sw.get("seeds"):
        swapped = {k: v for k, v in sw.items() if k in STAT_NAMES}
        top = max(swapped, key=swapped.get)
        rest = max((v for k, v in swapped.items() if k != top), default=None)

        def rates(k: str) -> str:  # the same plan's rates with the best real-valued N, where measured
            return f" ({sw[k + '_rates']:.2f}x at its rates with the best N)" if k + "_rates" in sw else ""
        out += (f" A {sw['pilot_spp']}-sample pilot's plan, in one round (median of {sw['seeds']}), scores "
                f"{sw['pilot']:.2f}x there{rates('pilot')}; with the big pilot's {STAT_NAMES[top]} swapped in alone "
                f"{swapped[top]:.2f}x{rates(top)}"
                + (f", with any other single statistic at most {rest:.2f}x" if rest is not None else "")
                + f": of the small pilot's estimates, its {top.replace('V0', 'V_0')} costs the plan most.")
    if c.get("realized_seeds"):
        out += (f" The real jobs at 1e-3 (the default settings: their pilot, plan and both rounds; median of "
                f"{c['realized_seeds']}), scored there: {c['realized']:.2f}x in rays, {c['realized_rates']:.2f}x at "
                f"their rates with the best N (what their N allocation loses beside what their rates do), the pilot "
                f"{c['realized_pilot_share']:.1%} of their rays; in wall time the pilot's and the scheduling's own "
                "time, and what a ray costs, make the headline's figure of it.")
    return out


# LevelStats fields as the report names them
STAT_NAMES = {"V0": "V_0 (the camera level's variance)", "Vs": "V_i*", "Hs": "H_i*", "p": "p_i",
              "t": "ray costs t_i", "I": "pixel values I", "B": "strata terms B(k)"}


def oracle_note(sc: dict, need: float) -> str:
    """The big pilot's plan rendered (run.measure_scene's "oracle", bench/report/oracle.py):
    its speed-up in wall time over uniform at its relMSE, against the goal; "" if not measured."""
    o = sc.get("oracle")
    g = oracle_run.gain(o, sc.get("curves", {}).get("uniform") or [])
    if not g:
        return ""
    tu, x = g
    verdict = "at or above" if x >= need else "below"
    return (f" Rendered for real (that plan's N in one round at its rates, {len(o['times'])} runs, median; the pilot "
            f"and the scheduling not counted): relMSE {o['e']:.3g} in {o['t']:.3g} s, where uniform's curve takes "
            f"{tu:.3g} s: {x:.2f}x, the method's speed-up in wall time with near-exact, free pilot statistics, "
            f"{verdict} the goal of {need:g}x.")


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
            parts.append(f"{n} {with_range(r, h['tol_over_llvm_range'])}x the time" if r else f"{n} n/a")
        met = [n for n, h in heads.items() if h["tol_over_llvm"] and h["tol_over_llvm"] < 1]
        verdict = "met on every scene" if heads and len(met) == len(heads) else (
            f"met on {len(met)} of {len(heads)} scenes ({', '.join(met) or 'none'})")
        lines.append(f"1. tolfarm faster than Mitsuba 3 llvm_ad_rgb to relMSE 1e-3: **{verdict}**; "
                     f"tolfarm / Mitsuba time: {'; '.join(parts)}. Why, per scene (tolfarm / llvm time = "
                     "throughput x per-sample error x fixed cost x residual x method, summary.why):")
        for sc in data.get("scenes", []):
            w = why(sc)
            if w:
                lines.append(f"   - {sc['name']}: {w}")
    by_name = {sc["name"]: sc for sc in data.get("scenes", [])}
    for name, need in SPEEDUP_GOALS.items():
        h = heads.get(name)
        if h and h["tol_over_uniform"]:
            s = 1 / h["tol_over_uniform"]
            rg = h["tol_over_uniform_range"]
            rg = rg and (1 / rg[1], 1 / rg[0], rg[2])
            line = (f"2. {name}: speed-up over tolfarm uniform = uniform time / tolfarm time = {with_range(s, rg)}x "
                    f"(goal >= {need}x): **{'met' if s >= need else 'not met'}**.")
        else:
            reason = h["how"]["tolfarm"] if h else "scene not in this run"
            line = f"2. {name}: no time to 1e-3 for both curves ({reason})."
        sc = by_name.get(name, {})
        lines.append(line + model_note(sc.get("model_gains") or sc.get("ceiling"), need) + oracle_note(sc, need))
    cal = calibration_ratios(data)
    if cal:
        ok = all((x := judged(r)) is not None and in_band(x) for r in cal)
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
