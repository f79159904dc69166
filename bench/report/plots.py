"""The report's figures (matplotlib, Agg): one PNG per figure under docs/report/, each with a footer
naming the machine, the versions and how many runs its timings are the median of
(machine.figure_runs)."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import NullFormatter  # noqa: E402

from . import summary  # noqa: E402
from .curves import TARGET  # noqa: E402

CURVES = (("uniform", "tolfarm uniform", "C0", "o"), ("tolfarm", "tolfarm to a tolerance", "C3", "s"),
          ("mitsuba_llvm", "Mitsuba 3 llvm_ad_rgb", "C2", "^"), ("mitsuba_scalar", "Mitsuba 3 scalar_rgb", "C7", "v"))


def _save(fig, path: Path, footer: str) -> str:
    fig.text(0.01, 0.005, footer, fontsize=6.5, color="0.35", ha="left", va="bottom", wrap=True)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path.name


def error_time(scene: dict, path: Path, footer: str) -> str:
    """relMSE and RMSE against time. A point whose median error is not above the reference's noise
    (relMSE <= 0, or RMSE 0: scenes.rmse) has no place on a log axis and is left out, and so is a
    band wherever a run's error is; the panel says how many."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    dropped = {"e": 0, "r": 0}
    for key, label, color, marker in CURVES:
        pts = scene["curves"].get(key) or []
        if not pts:
            continue
        for ax, k, runs in zip(axes, ("e", "r"), ("relmse", "rmse")):
            keep = [p for p in pts if p[k] > 0]
            dropped[k] += len(pts) - len(keep)
            if not keep:
                continue
            t = [p["t"] for p in keep]
            ax.loglog(t, [p[k] for p in keep], marker=marker, color=color, label=label)
            lo = np.array([min(p[runs]) for p in keep])
            hi = np.array([max(p[runs]) for p in keep])
            ax.fill_between(t, np.where(lo > 0, lo, np.nan), hi, where=lo > 0, color=color, alpha=0.12, lw=0)
    for ax, k in zip(axes, ("e", "r")):
        if dropped[k]:
            ax.text(0.02, 0.02, f"{dropped[k]} point(s) below the reference's noise: not plotted",
                    transform=ax.transAxes, fontsize=7, color="C3", va="bottom")
    axes[0].axhline(TARGET, color="0.5", ls="--", lw=0.8)
    axes[0].set_ylabel("relMSE (reference noise subtracted)")
    axes[1].set_ylabel("RMSE (linear radiance, ref. noise subtracted)")
    for ax in axes:
        ax.set_xlabel("wall time, s (median of runs; band: min-max)")
        ax.grid(True, which="both", alpha=0.3)
        ax.xaxis.set_minor_formatter(NullFormatter())
    axes[0].legend(fontsize=8)
    w, h = scene["size"]
    fig.suptitle(f"{scene['name']} ({w}x{h}, max_depth {scene['max_depth']}): error against time")
    return _save(fig, path, footer)


def calibration(results: list[dict], path: Path, footer: str) -> str:
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    ax = axes[0]
    allv = []
    for i, sc in enumerate(results):
        pts = sc["curves"].get("tolfarm") or []
        x = [p["x"] for p in pts]
        y = [max(p["e"], 1e-9) for p in pts]
        allv += x + y
        line, = ax.loglog(x, y, marker="os^vD"[i % 5], label=sc["name"], ls="-", lw=0.8)
        sp = [(p["x"], p["relmse_spread"]) for p in pts if p.get("relmse_spread")]
        if sp:  # the same runs judged by their own spread (curves.relmse_from_spread): hollow, dotted
            ax.loglog(*zip(*sp), marker="os^vD"[i % 5], mfc="none", ls=":", lw=0.8, color=line.get_color())
            allv += [v for _, v in sp]
    if allv:
        lo, hi = min(allv) / 2, max(allv) * 2
        g = np.array([lo, hi])
        ax.loglog(g, g, color="k", lw=0.8, label="achieved = requested")
        b0, b1 = summary.BAND
        ax.fill_between(g, b0 * g, b1 * g, color="0.5", alpha=0.2, label=f"[{b0}, {b1}] x requested")
    ax.set_xlabel("requested image_relmse")
    ax.set_ylabel("achieved relMSE (hollow: from the runs' spread)")
    ax.legend(fontsize=7)
    ax.grid(True, which="both", alpha=0.3)
    ax = axes[1]
    labels, ratios = [], []
    for row in summary.calibration_ratios({"scenes": results}):
        r = summary.judged(row)  # as goal 3 is judged
        if r is not None:
            labels.append(f"{row[0]}\n{row[1].split('_')[1]} {row[2]:.3g}")
            ratios.append(max(r, 1e-3))
    ax.scatter(range(len(ratios)), ratios, c=["C3" if summary.in_band(r) else "C1" for r in ratios], zorder=3)
    ax.axhspan(*summary.BAND, color="0.5", alpha=0.2)
    ax.axhline(1, color="k", lw=0.8)
    ax.set_yscale("log")
    ax.set_xticks(range(len(ratios)), labels, rotation=90, fontsize=5.5)
    ax.set_ylabel("achieved / requested (from the runs' spread)")
    ax.grid(True, axis="y", which="both", alpha=0.3)
    fig.suptitle("Calibration: requested tolerance against achieved error")
    return _save(fig, path, footer)


def variance_ratio(results: list[dict], path: Path, footer: str) -> str:
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for sc in results:
        v = sc.get("variance")
        if not v or v.get("ratio_median") is None:
            continue
        e = np.array(v["hist_edges"])
        c = np.array(v["hist_counts"], float)
        ax.step(e[:-1], c / max(c.sum(), 1), where="post",
                label=f"{sc['name']} (median {v['ratio_median']:.2f})")
    ax.axvline(0, color="k", lw=0.8)
    ax.set_xlabel("log10(measured / predicted Var[F] of one camera sample), pixels the plan sized")
    ax.set_ylabel("share of pixels")
    ax.legend(fontsize=7)
    ax.grid(True, alpha=0.3)
    fig.suptitle("Predicted against measured per-pixel variance (run nearest relMSE 1e-3)")
    return _save(fig, path, footer)


def cost(results: list[dict], path: Path, footer: str) -> str:
    have = [sc for sc in results if sc.get("cost")]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    names = [sc["name"] for sc in have]
    x = np.arange(len(have))
    bottom = np.zeros(len(have))
    for stage, color, label in (("pilot", "C1", "pilot"), ("scheduling", "C4", "scheduling"),
                                ("final", "C3", "final"), ("verify", "C2", "verification round (2nd final round / top-up)")):
        v = np.array([sc["cost"]["times_s"].get(stage, 0.0) for sc in have])
        axes[0].bar(x, v, bottom=bottom, color=color, label=label)
        bottom += v
    axes[0].set_xticks(x, names, rotation=20, fontsize=8)
    axes[0].set_ylabel("seconds (one run, tolerance nearest 1e-3)")
    axes[0].legend(fontsize=8)
    for j, stage in enumerate(("uniform", "pilot", "final")):
        axes[1].bar(x + (j - 1) * 0.27, [sc["cost"]["rays_per_sample"][stage] for sc in have], 0.27,
                    label=stage)
    axes[1].set_xticks(x, names, rotation=20, fontsize=8)
    axes[1].set_ylabel("rays per camera sample")
    axes[1].legend(fontsize=8)
    fig.suptitle("Cost of the method: time per stage, rays per camera sample")
    return _save(fig, path, footer)


def rates(results: list[dict], path: Path, footer: str) -> str:
    have = [sc for sc in results if sc.get("cost")]
    fig, axes = plt.subplots(1, max(len(have), 1), figsize=(3.2 * max(len(have), 1), 3.4), squeeze=False)
    for ax, sc in zip(axes[0], have):
        for lvl, h in sc["cost"]["rates"].items():
            e = np.array(h["edges"])
            c = np.array(h["counts"], float)
            ax.step(e[:-1], c / max(c.sum(), 1), where="post", label=f"{lvl} (median {h['median']:.2f})")
        ax.axvline(0, color="k", lw=0.6)
        ax.set_title(sc["name"], fontsize=9)
        ax.set_xlabel("log2 rate (<0 roulette, >0 split)", fontsize=8)
        ax.legend(fontsize=6)
    axes[0][0].set_ylabel("share of pixels")
    fig.suptitle("Distribution of the rates over pixels (run nearest relMSE 1e-3)")
    return _save(fig, path, footer)


def scaling(sc: dict, path: Path, footer: str) -> str:
    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    farm = sc.get("farm")
    if farm and "workers" in farm:
        labels = [f"{n} worker(s)" for n in farm["workers"]] + ["local, 2 threads"]
        vals = [w["median_s"] for w in farm["workers"].values()] + [farm["local"]["median_s"]]
        axes[0].bar(labels, vals, color=["C0", "C2", "C7"][:len(vals)])
        axes[0].set_ylabel("seconds per job")
        axes[0].set_title(f"farm: {farm['scene']} {farm['size'][0]}x{farm['size'][1]}, relMSE {farm['tolerance']:g}",
                          fontsize=9)
    else:
        axes[0].text(0.5, 0.5, (farm or {}).get("error", "farm not measured"), ha="center", wrap=True, fontsize=8)
    res = sc.get("resolution") or []
    if res:
        px = [r["pixels"] for r in res]
        axes[1].loglog(px, [r["uniform_s"] for r in res], "o-",
                       label=f"uniform {res[0].get('uniform_spp', sc.get('resolution_spp'))} spp")
        axes[1].loglog(px, [r["tolfarm_s"] for r in res], "s-", color="C3",
                       label=f"tolfarm relMSE {sc['resolution_tol']:g}")
        llvm = [r for r in res if "llvm_s" in r]
        if llvm:
            axes[1].loglog([r["pixels"] for r in llvm], [r["llvm_s"] for r in llvm], "^-", color="C2",
                           label=f"Mitsuba llvm {llvm[0]['llvm_spp']} spp")
        axes[1].loglog(px, [res[0]["uniform_s"] * p / px[0] for p in px], "k:", lw=0.8, label="proportional")
        axes[1].set_xlabel("pixels")
        axes[1].set_ylabel("seconds")
        axes[1].legend(fontsize=7)
        axes[1].set_title(f"{sc['resolution_scene']}: time against resolution", fontsize=9)
    tri = sc.get("triangles") or []
    if tri:
        n = [r["triangles"] for r in tri]
        axes[2].semilogx(n, [r["uniform_s"] for r in tri], "o-", label=f"render, uniform {sc['triangles_spp']} spp")
        axes[2].semilogx(n, [r["build_s"] for r in tri], "^-", label="Embree build")
        axes[2].set_xlabel("triangles")
        axes[2].set_ylabel("seconds")
        axes[2].legend(fontsize=7)
        axes[2].set_title(f"{sc['triangles_scene']}: time against triangle count", fontsize=9)
    for ax in axes:
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.grid(True, which="both", alpha=0.3)
    fig.suptitle("Scaling")
    return _save(fig, path, footer)


def references(images: list[tuple[str, np.ndarray]], path: Path, footer: str) -> str:
    fig, axes = plt.subplots(1, len(images), figsize=(2.6 * len(images), 3), squeeze=False)
    for ax, (name, img) in zip(axes[0], images):
        srgb = np.clip(img, 0, 1)
        srgb = np.where(srgb <= 0.0031308, 12.92 * srgb, 1.055 * srgb ** (1 / 2.4) - 0.055)
        ax.imshow(srgb, interpolation="nearest")
        ax.set_title(name, fontsize=8)
        ax.axis("off")
    fig.suptitle("References (sRGB, clipped)")
    return _save(fig, path, footer)
