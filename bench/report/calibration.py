"""Calibration of the error metric: the pixel modes' promise, and predicted against measured variance.

Pixel modes (issue 6 goal 3, issue 3 item 3): each scene is rendered in pixel_absolute and
pixel_relative at tolerances that ask for about `samples` camera samples in a typical pixel (read
off a short uniform probe), so that the tolerance, not the n_min floor, sets most pixels' N; each
tolerance in `seeds` independent runs, scored by bench/tolerance_scores over every pixel and over
the pixels whose N the plan sized, against the reference and from the runs' spread.

Variance (issue 3 item 2): the plan's predicted Var[F] of one camera sample at its rates against
the variance measured over `spp` fresh, independent camera samples rendered with those rates in
every pixel (as tests/renderer/test_prediction.py does): a pixel's own final samples are too few
(N = 1-10 on the mountains) for a per-pixel variance whose median means anything.
"""
from __future__ import annotations

import numpy as np

from bench.tolerance_scores import pixel_q, pixel_q_from_spread, pixel_target
from renderer.budget import BudgetSettings
from renderer import pooling
from renderer.tasks import Task, merge_results, run_tasks, tile_pixels

from .curves import tolerance_run
from .scenes import Reference, tile_for, uniform_sums

PIXEL_MODES = ("pixel_relative", "pixel_absolute")


def _scalar_ref(ref: Reference) -> tuple[np.ndarray, np.ndarray]:
    """(n,) reference scalar mean(RGB) and its variance (channels taken as fully correlated: an
    upper bound)."""
    return ref.image.mean(axis=2).ravel(), ((np.sqrt(ref.var).mean(axis=2)) ** 2).ravel()


def pixel_mode_tolerances(scene, samples: list[int], probe_spp: int, seed: int = 777) -> dict[str, list[float]]:
    """Per pixel mode, the tolerances that ask for about n camera samples (each n of `samples`) in
    the median pixel with any variance, from a probe_spp uniform render: t^2 = median(var / scale^2) / n."""
    sums = uniform_sums(scene, probe_spp, seed)
    var, img = sums.variance(), sums.image().mean(axis=1)
    live = var > 0
    if not live.any():
        return {}
    floor = BudgetSettings().relative_floor
    per_sample = {"pixel_absolute": float(np.median(var[live])),
                  "pixel_relative": float(np.median(var[live] / np.maximum(img[live], floor) ** 2))}
    return {m: [float(np.sqrt(per_sample[m] / n)) for n in samples] for m in PIXEL_MODES}


def pixel_mode_calibration(scene, ref: Reference, mode: str, value: float, seeds: int) -> dict:
    """`seeds` runs in a pixel mode at tolerance `value`. q = mean (error / target)^2 (the scalar
    pixel value): over all pixels and over the plan's sized pixels (N > n_min in every run) against
    the reference (those where the reference's variance is under a quarter of the target's), and
    over the sized pixels from the runs' spread."""
    R, Rv = _scalar_ref(ref)
    floor, n_min = BudgetSettings().relative_floor, BudgetSettings().n_min
    images, sized, times, predicted = [], None, [], []
    for k in range(seeds):
        res, dt = tolerance_run(scene, mode, value, 31337 + 101 * k)
        img = res.out.image.mean(axis=2).ravel()
        mask = res.schedule.plan.N > n_min
        sized = mask if sized is None else sized & mask
        images.append(img)
        times.append(dt)
        predicted.append(res.summary["tolerance"]["predicted_error"])
    # against the reference, the pixels where its own noise is near the target's are left out: a
    # handful of them (the radiosity box's light: 8 of 4070, Var[ref] > t^2) carried 99.96% of the
    # subtracted noise and made q 70 or negative, whatever the render (over all pixels too: with
    # them the radiosity box's pixel_absolute q came out negative, shown as 0.00)
    quiet_ref = Rv < 0.25 * pixel_target(mode, value, R, floor) ** 2
    quiet = sized & quiet_ref
    q_sized = [pixel_q(mode, value, img, R, Rv, floor, quiet) for img in images]
    q_all = [pixel_q(mode, value, img, R, Rv, floor, quiet_ref) for img in images]
    out = {"mode": mode, "requested": value, "seeds": seeds, "sized_share": float(sized.mean()),
           "noisy_ref_pixels": int((sized & ~quiet).sum()), "noisy_ref_pixels_all": int((~quiet_ref).sum()),
           "q_all": float(np.mean(q_all)), "q_sized": float(np.mean(q_sized)),
           "q_sized_spread": (pixel_q_from_spread(mode, value, np.array(images), R, floor, sized)
                              if seeds > 1 else None),
           "predicted_over_requested": float(np.median(predicted)) / value, "time": float(np.median(times))}
    return out


def measured_variance(scene, rates: np.ndarray, spp: int, seed: int) -> np.ndarray:
    """(n,) variance of one camera sample (scalar mean RGB) over spp independent samples per pixel
    at the given (n, L) rates, on every core."""
    W, H = scene.size
    tasks = [Task(px, np.zeros(px.size, np.int64), np.full(px.size, spp, np.int64), rates=rates[px])
             for px in tile_pixels(W, H, tile_for(scene))]
    sums, _ = merge_results(W * H, tasks, run_tasks(scene.compiled, tasks, seed, scene.trace))
    return sums.variance()


def variance_calibration(scene, res, ref: Reference, spp: int, seed: int = 4711) -> dict:
    """Predicted against measured Var[F] of one camera sample at the plan's rates (module
    docstring), over the pixels whose N the plan sized (at n_min the prediction only has to stay
    below the target, and is shrunk toward the neighbours' on purpose: hard case 3) and over every
    pixel with variance (and the mean ratio and the ratio of sums over the sized ones); and the
    mean z^2 of the image's actual errors against the error map it was delivered with (map_z2),
    over the sized pixels and over the rest (held at n_min, their map pooled from the neighbours on
    purpose)."""
    plan = res.schedule.plan
    meas = measured_variance(scene, plan.rates, spp, seed)
    pred = plan.var_sample
    has = (meas > 0) & (pred > 0)
    planned = plan.N > BudgetSettings().n_min
    sized = has & planned
    ratio = meas[sized] / pred[sized]
    R, Rv = _scalar_ref(ref)
    err2 = (res.out.image.mean(axis=2).ravel() - R) ** 2
    pred_mean = (res.out.stderr_predicted ** 2).ravel()
    z2 = map_z2(err2, pred_mean, Rv)
    z_ok = pred_mean + Rv > 0
    z_sized, z_rest = planned & z_ok, ~planned & z_ok
    lr = np.clip(np.log10(np.maximum(ratio, 1e-300)), -2.0, 1.999)  # beyond 100x off: in the end bins
    counts, edges = np.histogram(lr, bins=60, range=(-2, 2))
    return {"spp": spp, "ratio_median": float(np.median(ratio)) if ratio.size else None,
            "ratio_median_all": float(np.median(meas[has] / pred[has])) if has.any() else None,
            "ratio_mean": float(np.mean(ratio)) if ratio.size else None,
            # a pixel's variance over 256 samples is skewed where a rare sample carries it (a
            # Bernoulli pixel at p = 0.01: median s^2 / sigma^2 0.79, mean 1.00), so the median
            # reads low there; the ratio of sums is unbiased (and led by the brightest pixels)
            "ratio_of_sums": float(meas[sized].sum() / pred[sized].sum()) if ratio.size else None,
            "within_half_double": float(np.mean((ratio >= 0.5) & (ratio <= 2))) if ratio.size else None,
            "pixels": int(ratio.size), "sized_share": float(sized.mean()),
            "z2_sized": _mean_se(z2[z_sized]), "z2_rest": _mean_se(z2[z_rest]), "z2_rest_share": float(z_rest.mean()),
            "hist_counts": counts.tolist(), "hist_edges": edges.tolist()}


def map_z2(err2: np.ndarray, map2: np.ndarray, ref_var: np.ndarray) -> np.ndarray:
    """(n,) z^2 of each pixel's actual squared error against the error map's variance, the
    reference's own noise added to the prediction rather than subtracted from the error (a
    subtraction went negative where that noise is near the pixel's own: the radiosity box's
    light); mean 1 = a calibrated map. 0 where both variances are 0."""
    return pooling.ratio(err2, map2 + ref_var)


def _mean_se(x: np.ndarray) -> list[float] | None:
    """[mean, its standard error] of x, None if empty."""
    return [float(np.mean(x)), float(np.std(x) / np.sqrt(x.size))] if x.size else None
