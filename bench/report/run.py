"""`python -m bench.report [--quick] [--regenerate-refs]`: measure everything, write docs/report.md.

Order: machine and Mitsuba probe; per scene the references (cached), the four error-time curves,
calibration in the three tolerance modes, the cost of the method; then the scaling runs; then the
figures and the markdown. Measurements are saved after every scene to
bench/out/report/<mode>/results.json; --resume keeps the scenes already there, --replot only
redraws the figures and the markdown from that file.
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from bench.efficiency_model import model_study, realized_gains, statistic_swaps

from . import calibration, curves, machine, markdown, oracle, plots, scaling, scenes, summary
from .mitsuba_adapter import MitsubaAdapter

ROOT = scenes.ROOT
PRIORITY = ["cornell", "mountain_low"]


@dataclass
class Config:
    mode: str
    scale: float  # resolution factor on each scene's own size
    repeats: int
    # relMSE each sweep aims at: two points close on either side of the headline's 1e-3, so that
    # the log-log chord it is read from lies near the curve. A curve with a fixed cost per render
    # (tolfarm's pilot and planning) is convex in log-log, and its chord from 2e-3 to 7e-4 read
    # ~6% above the time measured at 1e-3 itself (low mountain 128^2: 28.1 against 26.5 ms);
    # a nearly proportional one (Mitsuba's) ~1%
    uniform_targets: list = field(default_factory=lambda: [4e-3, 2e-3, 1.25e-3, 8e-4])
    tol_targets: list = field(default_factory=lambda: [4e-3, 2e-3, 1.25e-3, 8e-4])
    llvm_targets: list = field(default_factory=lambda: [4e-3, 2e-3, 1.25e-3, 8e-4])
    scalar_targets: list = field(default_factory=lambda: [6e-3, 2.5e-3, 9e-4])
    probe_spp: int = 8
    # a second, deeper target where it is cheap (the predicted uniform render to it at most
    # deep_max_samples camera samples): the mountains' renders to 1e-3 take ~0.05-0.1 s, in which
    # the pilot's fixed cost weighs most; at deep_target it is paid once over ~10x the samples.
    # Their references are then made quieter (deep_ref_noise) to measure that far
    deep_target: float = 1e-4
    deep_max_samples: float = 4e6
    deep_ref_noise: float = 1e-5
    ref_spp_batch: int = 64  # tolfarm reference batch (camera samples per pixel)
    ref_spp_batch_mitsuba: int = 128
    # enough for gap_room, whose variance per sample is ~30x the boxes': 96 batches left its
    # reference's own noise at 1.3e-3, above the 1e-3 the headline reads (session 8); the noise
    # goal or ref_max_seconds ends the other scenes' long before
    ref_max_batches: int = 1024
    ref_noise_goal: float = 1.5e-4  # relMSE of the reference itself (subtracted, but kept small)
    ref_max_seconds: float = 300.0  # per tolfarm reference (Mitsuba's: half)
    # the pixel modes' tolerances ask for about this many camera samples in the median pixel with
    # variance (calibration.pixel_mode_tolerances): enough that the tolerance, not n_min, sets N
    pixel_samples: list = field(default_factory=lambda: [16, 64])
    pixel_probe_spp: int = 16
    pixel_seeds: int = 3  # independent runs per pixel-mode tolerance (2 at least: the spread)
    # fresh camera samples per pixel at the plan's rates for the measured Var[F] (the median of a
    # chi-square ratio with 255 degrees of freedom is within 0.3% of its mean)
    variance_spp: int = 256
    res_scene: str = "cornell"
    res_sizes: list = field(default_factory=lambda: [256, 512, 1024])
    # the probe's: uniform's own spp is sized from it to reach res_tol (scaling.py). A pixel's own
    # variance from few samples reads low where rare paths carry it: Cornell 256^2 relMSE x spp
    # 0.154 / 0.225 / 0.261 from 4 / 16 / 64 samples, against 0.267 measured from the rows' spread
    res_spp: int = 64
    res_tol: float = 1e-2
    tri_scene: str = "mountain_low"
    tri_grid: list = field(default_factory=lambda: [32, 128, 512])
    tri_spp: int = 8
    farm_scene: str = "cornell"
    # ~12 CPU s at 128^2: long enough that the workers' speed-up and the farm's overhead are the
    # job's, not its fixed ~0.3-0.5 s of scheduling and verification tasks (at 1e-2, a 0.16 s job,
    # 2 workers took 2.2x local's time; at 2.5e-4, ~6 CPU s, 1.61-1.76x and 22-25%);
    # bench/farm_scaling.py measures both in detail
    farm_tol: float = 1.25e-4
    # samples per pixel of the pilot whose statistics are taken as exact by the variance model's
    # gains (goal 2's scenes). Its own noise inflates the planner's figure a little: Cornell 128^2
    # 1.39x / 1.37x / 1.37x from 64 / 256 / 512 samples
    model_truth_spp: int = 256
    # repeats of every point on the scenes cheap enough for deep_target (_deep_config): their
    # renders to 1e-3 last ~0.03-0.06 s, where the shared machine's noise moved tolfarm / llvm by
    # 0.9-1.35x between runs of 3 (session 19-20's reports); 9 cost ~20 s more per scene
    cheap_repeats: int = 9


def config(quick: bool) -> Config:
    if not quick:
        # half of each scene's own resolution (256^2 -> 128^2; gap_room keeps its 32^2): at full size
        # the Cornell box alone took ~19 min of the 30 the issue allows (session 2's run)
        return Config(mode="full", scale=0.5, repeats=3)
    return Config(mode="quick", scale=0.25, repeats=1, cheap_repeats=1, ref_max_batches=48, ref_noise_goal=3e-4,
                  ref_max_seconds=40.0, res_sizes=[32, 64, 128], tri_grid=[16, 32, 64], farm_tol=2e-2,
                  model_truth_spp=32, pixel_seeds=2, variance_spp=64)


def measure_scene(name: str, cfg: Config, adapter: MitsubaAdapter, regenerate: bool, log,
                  partial=lambda out: None) -> tuple[dict, object]:
    """Every measurement of one scene; `partial(out)` after each curve (saved, for interrupted runs)."""
    sc = scenes.load(name, cfg.scale)
    W, H = sc.size
    out = {"name": name, "size": [W, H], "triangles": sc.compiled.n_triangles,
           "max_depth": sc.trace.max_depth, "curves": {}, "notes": []}
    out["warm_s"] = curves.warm(sc)
    cfg, deep = _deep_config(sc, cfg)
    if deep:
        out["deep_target"] = cfg.deep_target
    out["repeats"] = cfg.repeats
    t = time.perf_counter()
    ref, mref = scenes.references(sc, adapter, cfg, regenerate,
                                  min(cfg.ref_noise_goal, cfg.deep_ref_noise) if deep else None)
    out.update(_reference_record(ref, mref, time.perf_counter() - t))
    log(f"{name} {W}x{H}: reference {ref.renderer} (noise {ref.noise_relmse:.2e})")
    keep, llvm_sweeps, llvm_k = _paired_curves(sc, ref, mref, adapter, cfg, out, log)
    partial(out)
    if keep:
        _method_measurements(sc, keep, ref, cfg, out)
    if adapter.available and mref is not None:
        _mitsuba_curves(sc, mref, adapter, cfg, llvm_sweeps, llvm_k, out, log, partial)
    if name in summary.SPEEDUP_GOALS:
        t = time.perf_counter()
        gains, best, score, held = model_study(sc.compiled, W, H, sc.trace, 1e-3, cfg.model_truth_spp)
        gains["swaps"] = statistic_swaps(sc.compiled, W, H, sc.trace, 1e-3, score, held)
        gains.update(realized_gains(sc.compiled, W, H, sc.trace, 1e-3, held))
        out["model_gains"] = {**gains, "seconds": time.perf_counter() - t}
        log(f"  model gains {out['model_gains']}")
        out["oracle"] = oracle.runs(sc, ref, best, cfg.repeats)
        log(f"  oracle {out['oracle']['t']:.3g} s, relMSE {out['oracle']['e']:.3g}")
    tols = calibration.pixel_mode_tolerances(sc, cfg.pixel_samples, cfg.pixel_probe_spp)
    out["pixel_modes"] = [dict(calibration.pixel_mode_calibration(sc, ref, mode, t, cfg.pixel_seeds), samples=n)
                          for mode, ts in tols.items() for n, t in zip(cfg.pixel_samples, ts)]
    return out, ref


def _deep_config(sc, cfg: Config) -> tuple[Config, bool]:
    """cfg with this scene's sweeps also reaching deep_target where that is cheap (Config), and
    more repeats there (cheap_repeats), and whether it is."""
    W, H = sc.size
    deep = bool(cfg.deep_target) and curves.spread_probe(sc, cfg.probe_spp) / cfg.deep_target * W * H <= cfg.deep_max_samples
    if not deep:
        return cfg, False
    # a point close on either side of it, as the sweeps have around 1e-3 (Config)
    aim = [1.25 * cfg.deep_target, 0.8 * cfg.deep_target]
    return replace(cfg, uniform_targets=cfg.uniform_targets + aim, tol_targets=cfg.tol_targets + aim,
                   llvm_targets=cfg.llvm_targets + aim, repeats=max(cfg.repeats, cfg.cheap_repeats)), True


def _reference_record(ref, mref, lookup_s: float) -> dict:
    """What the results keep of the references, and how far Mitsuba's is from tolfarm's."""
    out = {"reference": {"renderer": ref.renderer, "noise_relmse": ref.noise_relmse, "seconds": ref.seconds,
                         "lookup_s": lookup_s}}
    if mref is not None:
        m = {"renderer": mref.renderer, "noise_relmse": mref.noise_relmse, "seconds": mref.seconds}
        if mref is not ref:
            n = ref.image.size
            m["mismatch_relmse"] = scenes.relmse(mref.image, ref) - mref.noise_relmse
            m["mean_ratio"] = float(mref.image.mean() / ref.image.mean())
            m["mean_ratio_se"] = float(np.sqrt((mref.var.sum() + ref.var.sum()) / n ** 2) / ref.image.mean())
        out["mitsuba_reference"] = m
    return out


def _paired_curves(sc, ref, mref, adapter: MitsubaAdapter, cfg: Config, out: dict, log):
    """The uniform and tolerance curves into out["curves"], with Mitsuba llvm's repeats
    interleaved where it runs: (the run nearest 1e-3, llvm's sweeps or None, llvm's probe k)."""
    k = curves.uniform_probe(sc, ref, cfg.probe_spp)
    out["uniform_k_probe"] = k
    if ref.spp and ref.renderer.startswith("tolfarm uniform"):  # thousands of samples: robust to fireflies
        k = max(k, ref.noise_relmse * ref.spp)
    peer, llvm_k = None, None
    if adapter.available and mref is not None:
        try:  # llvm's repeats run interleaved with ours (goal 1 is judged on tolfarm / llvm)
            llvm_k, llvm_spps = curves.mitsuba_spps(adapter, sc, mref, "llvm_ad_rgb", cfg.llvm_targets, cfg.probe_spp)
            peer = (lambda rep: adapter.sweep(sc, "llvm_ad_rgb", llvm_spps, 1, mref, seed=1 + 7919 * rep))
        except Exception as exc:  # a crash of the peer is reported, not fatal
            out["notes"].append(f"llvm_ad_rgb probe failed: {exc}")
            log(f"  llvm_ad_rgb probe failed: {exc}")

    def paired(with_peer):
        return curves.paired_curves(sc, ref, curves.spp_for(k, cfg.uniform_targets), cfg.tol_targets,
                                    cfg.repeats, with_peer)

    try:
        upts, pts, keep, llvm_sweeps = paired(peer)
    except RuntimeError as exc:  # the peer crashed mid-sweep: measure ours again without it
        if peer is None:
            raise
        out["notes"].append(f"llvm_ad_rgb failed while interleaved: {exc}")
        log(f"  llvm_ad_rgb failed while interleaved: {exc}")
        upts, pts, keep, llvm_sweeps = paired(None)
    out["curves"]["uniform"], out["curves"]["tolfarm"] = upts, pts
    log(f"  uniform {[(p['x'], round(p['t'], 2), f'{p[chr(101)]:.2e}') for p in upts]}")
    log(f"  tolfarm {[(p['x'], round(p['t'], 2), f'{p[chr(101)]:.2e}') for p in pts]}")
    return keep, llvm_sweeps, llvm_k


def _method_measurements(sc, keep: dict, ref, cfg: Config, out: dict) -> None:
    """From the tolerance run nearest 1e-3: the variance calibration, the cost of the method and
    what the RMSE is made of."""
    res = keep["result"]
    out["variance"] = calibration.variance_calibration(sc, res, ref, cfg.variance_spp)
    out["cost"] = curves.cost_of_method(res, keep["tolerance"], out["curves"]["uniform"][-1]["rays_per_sample"])
    seen, edge = scenes.emission_seen(sc)
    out["rmse_pixels"] = {**scenes.error_concentration(res.out.image, ref, seen, edge),
                          "tolerance": keep["tolerance"], "sky": sc.has_sky}


def _mitsuba_curves(sc, mref, adapter: MitsubaAdapter, cfg: Config, llvm_sweeps, llvm_k, out: dict, log,
                    partial) -> None:
    """Mitsuba's llvm curve (from the interleaved sweeps where they ran) and scalar curve; a crash
    of the peer is reported, not fatal."""
    for key, variant, targets in (("mitsuba_llvm", "llvm_ad_rgb", cfg.llvm_targets),
                                  ("mitsuba_scalar", "scalar_rgb", cfg.scalar_targets)):
        try:
            sweeps = llvm_sweeps if variant == "llvm_ad_rgb" else None
            m = curves.mitsuba_curve(adapter, sc, mref, variant, targets, cfg.repeats, cfg.probe_spp, sweeps, llvm_k)
            out["curves"][key] = m["points"]
            out[f"{key}_meta"] = m["meta"]
            log(f"  {key} {[(p['x'], round(p['t'], 2), f'{p[chr(101)]:.2e}') for p in m['points']]}")
            partial(out)
        except Exception as exc:
            out["notes"].append(f"{variant} failed: {exc}")
            log(f"  {variant} failed: {exc}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.report", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny resolutions, 1 run per point (development)")
    ap.add_argument("--regenerate-refs", action="store_true", help="re-render the cached references")
    ap.add_argument("--resume", action="store_true", help="keep scenes already in results.json")
    ap.add_argument("--replot", action="store_true", help="only redraw figures and markdown from results.json")
    ap.add_argument("--scenes", nargs="*", help="subset of examples/ (default: all)")
    ap.add_argument("--no-scaling", action="store_true")
    ap.add_argument("--source-commit", default=None,
                    help="commit the measured code is (default: git rev-parse HEAD, '+dirty' if renderer/, "
                         "service/ or worker/ have uncommitted edits)")
    ap.add_argument("--with-full", type=Path, default=None,
                    help="results.json of a full run that was stopped early: its finished scenes are shown "
                         "first (with --replot of a quick run)")
    ap.add_argument("--write-gap-room", action="store_true", help="write examples/gap_room.json and exit")
    ap.add_argument("--md", type=Path, default=ROOT / "docs" / "report.md", help="markdown output")
    a = ap.parse_args(argv)
    if a.write_gap_room:
        print(scenes.write_gap_room())
        return 0
    cfg = config(a.quick)
    store = ROOT / "bench" / "out" / "report" / cfg.mode / "results.json"
    store.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.time()

    def log(msg: str) -> None:
        print(f"[{time.time() - t0:7.1f} s] {msg}", flush=True)

    data = json.loads(store.read_text()) if (a.resume or a.replot) and store.exists() else {}
    if a.resume and data:
        data["resumed"] = True
    if not a.replot:
        data = measure(a, cfg, data, store, log)
    write(a.md, data, log, json.loads(a.with_full.read_text()) if a.with_full else None)
    return 0


def _dump(store: Path, data: dict) -> None:
    store.write_text(json.dumps(data, indent=1, default=float))


def measure(a, cfg: Config, data: dict, store: Path, log) -> dict:
    load = machine.LoadMeter()
    data.setdefault("scenes", [])
    data["config"] = asdict(cfg)
    data["started"] = data.get("started") or time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    adapter = MitsubaAdapter()
    # the goals' scenes first, so an interrupted run (see --resume) has measured them
    names = a.scenes or sorted(scenes.example_names(), key=lambda n: (n not in PRIORITY, PRIORITY.index(n)
                                                                      if n in PRIORITY else 0, n))
    adapter.probe(scenes.load(names[0], cfg.scale))
    data["mitsuba"] = {"available": adapter.available, "reason": adapter.reason, "versions": adapter.versions}
    log(f"Mitsuba: {'available ' + json.dumps(adapter.versions) if adapter.available else adapter.reason}")
    done = {s["name"] for s in data["scenes"]}
    for name in names:
        t = time.perf_counter()
        if name in done:
            continue
        def partial(out):
            data["partial_scene"] = out
            _dump(store, data)

        sc, _ = measure_scene(name, cfg, adapter, a.regenerate_refs, log, partial)
        sc["seconds"] = time.perf_counter() - t
        data.pop("partial_scene", None)
        data["scenes"].append(sc)
        _dump(store, data)
    if not a.no_scaling and "scaling" not in data:
        data["scaling"] = run_scaling(cfg, log, adapter)
        _dump(store, data)
    data["machine"] = machine.describe(load, adapter.versions if adapter.available else None)
    data["source_commit"] = a.source_commit or machine.source_commit(ROOT)
    data["finished"] = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    data["wall_s"] = data.get("wall_s", 0.0) + load.elapsed()
    _dump(store, data)
    return data


def run_scaling(cfg: Config, log, adapter: MitsubaAdapter | None = None) -> dict:
    out = {"resolution_scene": cfg.res_scene, "resolution_probe_spp": cfg.res_spp, "resolution_tol": cfg.res_tol,
           "triangles_scene": cfg.tri_scene, "triangles_spp": cfg.tri_spp}
    t = time.perf_counter()
    out["triangles"] = scaling.triangle_scaling(cfg.tri_scene, cfg.tri_grid, cfg.scale, cfg.tri_spp, cfg.repeats)
    log(f"triangles {[(r['triangles'], round(r['uniform_s'], 2)) for r in out['triangles']]}")
    out["resolution"] = scaling.resolution_scaling(cfg.res_scene, cfg.res_sizes, cfg.res_spp, cfg.res_tol,
                                                   cfg.repeats, adapter=adapter)
    out["resolution_spp"] = out["resolution"][0]["uniform_spp"] if out["resolution"] else None
    log(f"resolution {[(r['size'], round(r['uniform_s'], 2), round(r['tolfarm_s'], 2)) for r in out['resolution']]}")
    try:
        out["farm"] = scaling.farm_scaling(cfg.farm_scene, cfg.scale, cfg.farm_tol, cfg.repeats)
        log(f"farm {json.dumps({k: round(v['median_s'], 2) for k, v in out['farm']['workers'].items()})}")
    except Exception as exc:  # the farm's processes failing is reported in the report
        out["farm"] = {"error": f"farm run failed: {exc}"}
        log(out["farm"]["error"])
    out["seconds"] = time.perf_counter() - t
    return out


def _full_part(full: dict, fig_dir: Path) -> tuple[dict, dict]:
    """An interrupted full run: its finished scenes (and the one in progress, if its uniform and
    tolfarm curves are done), with their error-time figures."""
    done = list(full.get("scenes", []))
    part = full.get("partial_scene")
    if part and {"uniform", "tolfarm"} <= set(part.get("curves", {})):
        done.append({**part, "notes": part.get("notes", []) + ["this scene's run was stopped before its last curves"]})
    full = {**full, "scenes": done}
    full.setdefault("machine", machine.describe(None, None))
    runs = machine.figure_runs(full)
    figs = {f"error_{sc['name']}": "report/" + plots.error_time(sc, fig_dir / f"full_error_time_{sc['name']}.png",
                                                                 machine.footer(full, runs[f"error_{sc['name']}"]))
            for sc in done}
    return full, figs


def write(md: Path, data: dict, log, full: dict | None = None) -> None:
    fig_dir = md.parent / "report"
    runs = machine.figure_runs(data)

    def footer(fig: str) -> str:
        return machine.footer(data, runs[fig])

    full_figs = {}
    if full is not None:
        full, full_figs = _full_part(full, fig_dir)
    figs = {}
    for sc in data.get("scenes", []):
        figs[f"error_{sc['name']}"] = plots.error_time(sc, fig_dir / f"error_time_{sc['name']}.png",
                                                       footer(f"error_{sc['name']}"))
    res = data.get("scenes", [])
    figs["calibration"] = plots.calibration(res, fig_dir / "calibration.png", footer("calibration"))
    figs["variance"] = plots.variance_ratio(res, fig_dir / "variance_ratio.png", footer("variance"))
    figs["cost"] = plots.cost(res, fig_dir / "cost.png", footer("cost"))
    figs["rates"] = plots.rates(res, fig_dir / "rates.png", footer("rates"))
    if data.get("scaling"):
        figs["scaling"] = plots.scaling(data["scaling"], fig_dir / "scaling.png", footer("scaling"))
    thumbs = [(sc["name"], img) for sc in res
              if (img := scenes.cached_image(sc["name"], tuple(sc["size"]))) is not None]
    if thumbs:
        figs["references"] = plots.references(thumbs, fig_dir / "references.png", footer("references"))
    md.write_text(markdown.render(data, {k: f"report/{v}" for k, v in figs.items()}, full, full_figs))
    log(f"wrote {md} and {len(figs)} figures in {fig_dir}")
