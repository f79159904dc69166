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


@njit(cache=True, inline="always")
def image_direction(x, y, inv_w, inv_h, fwd, right, up, tan_h, tan_v):
    """The camera's mapping: the unit direction (3 floats) through image position (x, y) (pixels,
    x right and y down from the image's top-left corner; inv_w, inv_h = 1 / width, 1 / height),
    in Mitsuba's convention (renderer.compiled.CompiledCamera). Inlined, so that each caller
    keeps its own float flags (the camera rays' fastmath among them) and its bits."""
    a = (2.0 * x * inv_w - 1.0) * tan_h
    b = (1.0 - 2.0 * y * inv_h) * tan_v
    dx = fwd[0] + a * right[0] + b * up[0]
    dy = fwd[1] + a * right[1] + b * up[1]
    dz = fwd[2] + a * right[2] + b * up[2]
    inv = 1.0 / math.sqrt(dx * dx + dy * dy + dz * dz)
    return dx * inv, dy * inv, dz * inv


@njit(cache=True, inline="always")
def image_position(px, py, pz, pos, fwd, right, up, tan_h, tan_v, width, height):
    """image_direction's inverse: the image position (x, y) (pixels, as there) of a world point
    (px, py, pz) in front of the camera."""
    dx, dy, dz = px - pos[0], py - pos[1], pz - pos[2]
    z = dx * fwd[0] + dy * fwd[1] + dz * fwd[2]
    u = (dx * right[0] + dy * right[1] + dz * right[2]) / (z * tan_h)
    v = (dx * up[0] + dy * up[1] + dz * up[2]) / (z * tan_v)
    return 0.5 * (u + 1.0) * width, 0.5 * (1.0 - v) * height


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
            dx, dy, dz = image_direction(col + jx, row + jy, inv_w, inv_h, fwd, right, up, tan_h, tan_v)
            origins[s, 0], origins[s, 1], origins[s, 2] = pos[0], pos[1], pos[2]
            dirs[s, 0] = dx
            dirs[s, 1] = dy
            dirs[s, 2] = dz
            s += uint64(1)


@njit(cache=True, nogil=True)
def _directions_kernel(x, y, fwd, right, up, tan_h, tan_v, width, height, out):
    inv_w, inv_h = 1.0 / width, 1.0 / height
    for i in range(x.shape[0]):
        out[i, 0], out[i, 1], out[i, 2] = image_direction(x[i], y[i], inv_w, inv_h, fwd, right, up, tan_h, tan_v)


def image_directions(cam: CompiledCamera, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """image_direction of the image positions (x[i], y[i]) (pixels, (n,) each): (n, 3) float64."""
    x, y = (np.ascontiguousarray(v, np.float64) for v in (x, y))
    out = np.empty((x.shape[0], 3))
    _directions_kernel(x, y, *(np.asarray(v, np.float64) for v in (cam.forward, cam.right, cam.up)),
                       float(cam.tan_half_h), float(cam.tan_half_v), int(cam.width), int(cam.height), out)
    return out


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
