"""Pinhole camera rays with a box pixel filter (Mitsuba's perspective sensor + `box` rfilter).

Each camera sample lands uniformly in its pixel and only there; its jitter is a pure function of
(seed, stream, pixel, sample index), see `renderer.rng`.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, uint64

from .compiled import CompiledCamera
from .rng import combine, key_pair


@njit(cache=True, nogil=True, fastmath=True)
def camera_rays_kernel(pos, fwd, right, up, tan_h, tan_v, width, height, seed, stream, pixels, first, count,
                       origins, dirs, keys):
    """Runs of camera samples: run i is samples first[i] .. first[i] + count[i] - 1 of pixel
    pixels[i] (all (P,) int64), written in order into the first sum(count) rows of origins
    (., 3) f32, dirs (., 3) f32 unit, keys (.,) uint64 (caller-owned buffers, reused)."""
    k_stream = combine(seed, stream)
    inv_w, inv_h = 1.0 / width, 1.0 / height
    s = uint64(0)
    for i in range(pixels.shape[0]):
        p = pixels[i]
        k_pixel = combine(k_stream, uint64(p))  # a run's samples share the pixel's key prefix
        row = p // width
        col = p - row * width
        for smp in range(first[i], first[i] + count[i]):
            k = combine(k_pixel, uint64(smp))  # == sample_key(seed, stream, p, smp)
            keys[s] = k
            jx, jy = key_pair(k)  # the jitter is the camera ray's own pair, DIM_SELF
            a = (2.0 * (col + jx) * inv_w - 1.0) * tan_h
            b = (1.0 - 2.0 * (row + jy) * inv_h) * tan_v
            dx = fwd[0] + a * right[0] + b * up[0]
            dy = fwd[1] + a * right[1] + b * up[1]
            dz = fwd[2] + a * right[2] + b * up[2]
            inv = 1.0 / math.sqrt(dx * dx + dy * dy + dz * dz)
            origins[s, 0], origins[s, 1], origins[s, 2] = pos[0], pos[1], pos[2]
            dirs[s, 0] = dx * inv
            dirs[s, 1] = dy * inv
            dirs[s, 2] = dz * inv
            s += uint64(1)


def camera_rays(cam: CompiledCamera, seed: int, stream: int, pixels: np.ndarray, samples: np.ndarray,
                out: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None, counts: np.ndarray | None = None):
    """Camera rays (origins, dirs, keys) of the (pixel, sample index) pairs, or with `counts` of
    the runs samples[i] .. samples[i] + counts[i] - 1 of pixels[i], written into `out` (buffers
    with at least as many rows as rays) or new arrays; see camera_rays_kernel for shapes."""
    counts = np.ones(pixels.shape[0], np.int64) if counts is None else np.ascontiguousarray(counts, np.int64)
    n = int(counts.sum())
    if out is None:
        out = (np.empty((n, 3), np.float32), np.empty((n, 3), np.float32), np.empty(n, np.uint64))
    camera_rays_kernel(
        np.asarray(cam.position, np.float64), np.asarray(cam.forward, np.float64),
        np.asarray(cam.right, np.float64), np.asarray(cam.up, np.float64),
        float(cam.tan_half_h), float(cam.tan_half_v), int(cam.width), int(cam.height),
        np.uint64(seed), np.uint64(stream),
        np.ascontiguousarray(pixels, np.int64), np.ascontiguousarray(samples, np.int64), counts, *out,
    )
    return out
