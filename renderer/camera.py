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


@njit(cache=True, nogil=True)
def camera_rays_kernel(pos, fwd, right, up, tan_h, tan_v, width, height, seed, stream, pixels, samples,
                       origins, dirs, keys):
    """pixels, samples (S,) int64 -> first S rows of origins (., 3) f32, dirs (., 3) f32 unit,
    keys (.,) uint64 (caller-owned buffers, reused across chunks)."""
    k_stream = combine(seed, stream)
    inv_w, inv_h = 1.0 / width, 1.0 / height
    p_last = -1
    k_pixel = k_stream
    for s in range(pixels.shape[0]):
        p = pixels[s]
        if p != p_last:  # a pixel's samples come in runs: hash its prefix once per run
            k_pixel = combine(k_stream, uint64(p))
            p_last = p
        k = combine(k_pixel, uint64(samples[s]))  # == sample_key(seed, stream, p, samples[s])
        keys[s] = k
        row = p // width
        col = p - row * width
        jx, jy = key_pair(k)  # the jitter is the camera ray's own pair, DIM_SELF
        x = (col + jx) * inv_w
        y = (row + jy) * inv_h
        a = (2.0 * x - 1.0) * tan_h
        b = (1.0 - 2.0 * y) * tan_v
        dx = fwd[0] + a * right[0] + b * up[0]
        dy = fwd[1] + a * right[1] + b * up[1]
        dz = fwd[2] + a * right[2] + b * up[2]
        inv = 1.0 / math.sqrt(dx * dx + dy * dy + dz * dz)
        for c in range(3):
            origins[s, c] = pos[c]
        dirs[s, 0] = dx * inv
        dirs[s, 1] = dy * inv
        dirs[s, 2] = dz * inv


def camera_rays(cam: CompiledCamera, seed: int, stream: int, pixels: np.ndarray, samples: np.ndarray,
                out: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None):
    """Camera rays (origins, dirs, keys) of the given (pixel, sample index) pairs, written into
    `out` (buffers with at least S rows) or new arrays; see camera_rays_kernel for shapes."""
    n = pixels.shape[0]
    if out is None:
        out = (np.empty((n, 3), np.float32), np.empty((n, 3), np.float32), np.empty(n, np.uint64))
    camera_rays_kernel(
        np.asarray(cam.position, np.float64), np.asarray(cam.forward, np.float64),
        np.asarray(cam.right, np.float64), np.asarray(cam.up, np.float64),
        float(cam.tan_half_h), float(cam.tan_half_v), int(cam.width), int(cam.height),
        np.uint64(seed), np.uint64(stream),
        np.ascontiguousarray(pixels, np.int64), np.ascontiguousarray(samples, np.int64), *out,
    )
    return out
