"""How an achieved error is scored against the tolerance asked for, per mode (issue 3 item 3,
issue 6 goal 3).

Shared by bench/calibration.py (run as a script: `from tolerance_scores import ...`) and
bench/report (`from bench.tolerance_scores import ...`), so both judge a pixel mode the same way.

The pixel modes promise each pixel's standard error: t (pixel_absolute, radiance) or
t * max(I, floor) (pixel_relative). Their score is q = mean over pixels of (error / target)^2 of
the scalar pixel value mean(RGB), the reference's own noise subtracted: q = 1 is perfect, and
sqrt(q) is the RMS error over the target. A pixel held at n_min camera samples may have less
variance than its target (hard cases 3 and 4: the sky, an emitter seen directly have none at all),
so q over every pixel sits below 1 without anything being mis-predicted; `mask` restricts q to
the pixels whose N the plan sized (N > n_min). Arrays are (n,) float64 per pixel; images of
several seeds (k, n).
"""
from __future__ import annotations

import numpy as np


def pixel_target(mode: str, t: float, ref: np.ndarray, floor: float) -> np.ndarray:
    """(n,) the standard error each pixel's scalar value may have; ref (n,) the scalar reference."""
    if mode == "pixel_absolute":
        return np.full(ref.shape, float(t))
    if mode == "pixel_relative":
        return t * np.maximum(ref, floor)
    raise ValueError(f"not a pixel mode: {mode!r}")


def pixel_q(mode: str, t: float, img: np.ndarray, ref: np.ndarray, ref_var: np.ndarray, floor: float,
            mask: np.ndarray | None = None) -> float:
    """q of one image (n,) against the reference (n,) whose own variance is ref_var (n,); NaN
    where the mask selects no pixel."""
    q = ((img - ref) ** 2 - ref_var) / pixel_target(mode, t, ref, floor) ** 2
    return _mean(q, mask)


def pixel_q_from_spread(mode: str, t: float, images: np.ndarray, ref: np.ndarray, floor: float,
                        mask: np.ndarray | None = None) -> float:
    """q from the seeds' spread alone: per pixel the variance of the k >= 2 seeds' values (ddof 1)
    over the target's square. Blind to the reference's noise (which is near the target where the
    reference is dark or noisy: the radiosity box's light, gap_room), unbiased as long as the
    renderer is (the z-tests)."""
    x = np.asarray(images, np.float64)
    if x.shape[0] < 2:
        raise ValueError("the spread needs at least 2 images")
    return _mean(np.var(x, axis=0, ddof=1) / pixel_target(mode, t, ref, floor) ** 2, mask)


def _mean(q: np.ndarray, mask: np.ndarray | None) -> float:
    if mask is not None:
        if not mask.any():
            return float("nan")
        q = q[mask]
    return float(np.mean(q))
