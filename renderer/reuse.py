"""The pilot's samples in the image, with weights that know nothing of the pixel's own pilot.

A pixel's value is a fixed-weight mix of its pilot's first-round mean X1_p (P1 samples at the
pilot rates, renderer.job.pilot_tasks), the mean XL_p of the later rounds the adaptive pilot took
(P - P1 samples, renderer.job.more_pilot) and its final mean Y_p (the plan's samples):

    I_p = w1_p X1_p + wL_p XL_p + (1 - w1_p - wL_p) Y_p

Each mean is unbiased, so I_p is if each weight is independent of the samples it multiplies. The
final samples are fresh whatever the plan decided, so (1 - w1 - wL) may depend on any pilot data.
A weight computed from the pixel's own pilot (or from its N, which is) would correlate with it: a
pilot that caught a firefly gets a larger variance, a larger N and a smaller weight, and the image
comes out dark (hard case 14). And whether later rounds exist depends on the first round (of every
pixel, p's included), so the first round's weight may not depend on them either:

    omega_p  per-sample weight, tau_p / v_p, from p's 3 x 3 neighbours' FIRST-round sums only,
             p left out: v_p = sum M2 / sum (count - 1) (the pilot's variance of one camera
             sample), tau_p the pixel's variance target from the same neighbours: t^2
             (pixel_absolute), (t max(I_p, floor))^2 (pixel_relative, I_p their mean), or for
             image_relmse the Lagrange share at the pilot's rates and cost,
             tau_p = t n sqrt(v_p c_p / a_p) / Lambda, a_p = 1 / (I_p^2 + eps),
             Lambda = sum_q sqrt(v_q a_q c_q) over the pixels of the other checkerboard colour,
             pooled over q and its diagonal neighbours (q's colour), scaled to the image
             (0 where those samples rest on fewer than MIN_HITS hits: rare events)
    w1_p     = min(P1 omega_p, P1 / (P1 + 1))
    wL_p     = min((P - P1) omega_p, P / (P + 1) - w1_p)   (P: rounds rendered, allowed here: the
             later rounds' samples are fresh given the decision to render them)

With the optimal mix the pixel's variance is v_F / (P v_F / v_P + N): the pilot is worth P v_F / v_P
final samples, and at w = P tau / v the final stage needs (1 - w) of the N it would need alone
(renderer.budget takes the pilot's part, PilotShare.var, out of each target). A wrong weight costs
efficiency (second order near the optimum), never bias; tests/renderer/test_reuse.py checks that
a pixel's weights do not move when its own pilot does, and the image's mean over seeds.

Before this the pilot was for statistics only: 10% of the Cornell box's rays at relMSE 1e-3
(128^2, an 8-sample pilot) and 42% of the low mountain's (4 samples).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .accum import SampleSums


@dataclass(frozen=True)
class PilotShare:
    """The pilot's part of each of n pixels' value: weight_first (n,) w1_p and weight_rest (n,)
    wL_p (module docstring), independent of the samples they weigh; var (n,) the variance they add,
    (w1^2 / P1 + wL^2 / (P - P1)) s_p^2 (squared radiance, s_p^2 the pixel's own per-sample variance
    over all its pilot rounds: the plan may use the pixel's own pilot, only the weights may not)."""

    weight_first: np.ndarray
    weight_rest: np.ndarray
    var: np.ndarray

    @property
    def weight(self) -> np.ndarray:
        """(n,) the pilot's total weight w1 + wL, what the final mean's weight 1 - w leaves."""
        return self.weight_first + self.weight_rest


def neighbour_sum(values: np.ndarray, width: int, height: int, own: bool = False,
                  offsets: tuple[tuple[int, int], ...] | None = None) -> np.ndarray:
    """(n,) the sum of values (n,) over each pixel's 3 x 3 neighbourhood (image order, clipped at
    the edges), the pixel itself left out unless own; offsets: only these (dy, dx) neighbours."""
    V = np.pad(np.asarray(values, np.float64).reshape(height, width), 1)
    out = np.zeros((height, width))
    for dy, dx in offsets or [(a, b) for a in (-1, 0, 1) for b in (-1, 0, 1)]:
        if own or (dy, dx) != (0, 0):
            out += V[1 + dy:1 + dy + height, 1 + dx:1 + dx + width]
    return out.ravel()


# The neighbours' first-round samples must rest on at least this many hits (Kish count, of ~32
# samples) before their spread sets a weight; below it the pilot stays out of the pixel's value
# (w = 0). Rare events (hard case 2: a tiny light under pure path tracing) leave a pixel's
# neighbours with no hit while its own pilot caught one: their zero spread would give that pilot
# the full weight, and the pixel the noise of one bright sample in 128.
MIN_HITS = 8.0

# a pixel and its diagonal neighbours: all of one checkerboard colour
SAME_COLOUR = ((0, 0), (-1, -1), (-1, 1), (1, -1), (1, 1))


def _pooled(samples: SampleSums, width: int, height: int, own: bool,
            offsets: tuple[tuple[int, int], ...] | None = None):
    """Per-sample variance v, mean value I, rays per sample c of the scalar pilot estimate, and
    the camera samples they rest on, pooled over the 3 x 3 neighbours (with or without the
    pixel; offsets: only those), each (n,); 0 where there is no data."""
    count = samples.count.astype(np.float64)

    def pool(x):
        return neighbour_sum(x, width, height, own, offsets)
    dof, cnt = pool(np.maximum(count - 1.0, 0.0)), pool(count)
    v = np.where(dof > 0, pool(samples.m2) / np.maximum(dof, 1.0), 0.0)
    I = np.where(cnt > 0, pool(samples.mean * count) / np.maximum(cnt, 1.0), 0.0)
    c = np.where(cnt > 0, pool(samples.rays.astype(np.float64)) / np.maximum(cnt, 1.0), 0.0)
    return v, I, c, cnt


def _relmse_scale(samples: SampleSums, width: int, height: int, eps: float) -> np.ndarray:
    """(n,) Lambda for each pixel: sum_q sqrt(v_q a_q c_q) over the other checkerboard colour's
    pixels q, times n / (pixels summed); v_q, a_q, c_q pooled over q and its diagonal neighbours,
    which are q's colour: p's samples enter nothing p's Lambda sums (and a sqrt of a 4-sample
    variance alone would be biased low, Jensen, putting too much weight on the pilot)."""
    v, I, c, _ = _pooled(samples, width, height, True, SAME_COLOUR)
    term = np.sqrt(v * c / (I ** 2 + eps))
    n = samples.count.shape[0]
    idx = np.arange(n)
    colour = (idx % width + idx // width) % 2
    out = np.zeros(n)
    for col in (0, 1):
        other = colour != col
        out[colour == col] = term[other].sum() * n / max(int(other.sum()), 1)
    return out


def sample_weight(first: SampleSums, width: int, height: int, mode: str, value: float,
                  relative_floor: float, relmse_eps: float) -> np.ndarray:
    """(n,) omega_p >= 0 (module docstring; inf where the neighbours show no variance) from the
    first pilot round's sums (image order); 0 where no neighbour has samples."""
    n = width * height
    v, I, c, cnt = _pooled(first, width, height, own=False)
    if mode == "pixel_absolute":
        tau = np.full(n, value ** 2)
    elif mode == "pixel_relative":
        tau = (value * np.maximum(I, relative_floor)) ** 2
    else:
        a = 1.0 / (I ** 2 + relmse_eps)
        lam = _relmse_scale(first, width, height, relmse_eps)
        tau = np.where(lam > 0, value * n * np.sqrt(v * c / a) / np.where(lam > 0, lam, 1.0), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        omega = np.where(v > 0, tau / np.where(v > 0, v, 1.0), np.inf)
    return np.where((cnt > 0) & (neighbour_hits(first, width, height) >= MIN_HITS), omega, 0.0)


def neighbour_hits(samples: SampleSums, width: int, height: int) -> np.ndarray:
    """(n,) the Kish count (sum f)^2 / sum f^2 of the camera samples of each pixel's 3 x 3
    neighbours, the pixel left out: how many samples their mean and spread rest on."""
    count = samples.count.astype(np.float64)
    s1 = neighbour_sum(samples.mean * count, width, height)
    s2 = neighbour_sum(samples.m2 + count * samples.mean ** 2, width, height)
    return np.where(s2 > 0, s1 * s1 / np.where(s2 > 0, s2, 1.0), 0.0)


def pilot_share(first: SampleSums, merged: SampleSums, width: int, height: int, mode: str,
                value: float, relative_floor: float, relmse_eps: float) -> PilotShare:
    """The pilot's weights and variance in each pixel (module docstring) from its first round's
    sums and all its rounds' (image order; every pixel has the same samples in each)."""
    n = width * height
    P1 = float(first.count.max(initial=0))
    P = float(merged.count.max(initial=0))
    if P1 < 1 or n == 0:
        z = np.zeros(n)
        return PilotShare(z, z.copy(), z.copy())
    omega = sample_weight(first, width, height, mode, value, relative_floor, relmse_eps)
    w1 = np.minimum(P1 * omega, P1 / (P1 + 1.0))
    wl = np.minimum((P - P1) * omega, np.maximum(P / (P + 1.0) - w1, 0.0)) if P > P1 else np.zeros(n)
    # the pixel's own spread over all its pilot samples: an unbiased estimate of what its part adds
    v = merged.variance()
    var = w1 * w1 * v / P1 + (wl * wl * v / (P - P1) if P > P1 else 0.0)
    return PilotShare(w1, wl, var)


def combine(first: SampleSums, rest: SampleSums | None, final: SampleSums, share: PilotShare) -> np.ndarray:
    """(n, 3) the image, w1 X1 + wL XL + (1 - w1 - wL) Y (module docstring); where a pixel has no
    final sample yet (a preview) the pilot's parts alone, renormalised."""
    w1, wl = _weights(first, rest, final, share)
    out = w1[:, None] * first.image() + (1.0 - w1 - wl)[:, None] * final.image()
    return out if rest is None else out + wl[:, None] * rest.image()


def combined_stderr(first: SampleSums, rest: SampleSums | None, final: SampleSums,
                    share: PilotShare) -> np.ndarray:
    """(n,) the measured standard error of each pixel's scalar value under combine, from each
    part's own spread (0 for a part with fewer than 2 samples)."""
    w1, wl = _weights(first, rest, final, share)
    var = w1 ** 2 * first.variance() / np.maximum(first.count, 1)
    var = var + (1.0 - w1 - wl) ** 2 * final.variance() / np.maximum(final.count, 1)
    if rest is not None:
        var = var + wl ** 2 * rest.variance() / np.maximum(rest.count, 1)
    return np.sqrt(var)


def _weights(first, rest, final, share):
    w1 = np.where(first.count > 0, share.weight_first, 0.0)
    wl = share.weight_rest if rest is None else np.where(rest.count > 0, share.weight_rest, 0.0)
    if rest is None:
        wl = np.zeros_like(w1)
    # no final sample yet: the pilot's parts carry the whole value (by their sample counts)
    none = final.count == 0
    if none.any():
        p1 = first.count.astype(np.float64)
        pl = np.zeros_like(p1) if rest is None else rest.count.astype(np.float64)
        tot = np.maximum(p1 + pl, 1.0)
        w1 = np.where(none, p1 / tot, w1)
        wl = np.where(none, pl / tot, wl)
    return w1, wl
