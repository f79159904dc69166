"""Closest-hit and occlusion by testing every triangle: the accel backend for scenes of a few
dozen triangles (`renderer.accel.backend_for`), where it beats Embree's BVH.

Rays go in blocks of BLOCK: a block's origins and directions are copied into small float32
arrays, then for each triangle one loop over the block runs the Moller-Trumbore test on every ray
of it. That inner loop has no branch and no reduction (each ray keeps its own best distance and
id, updated by selects), so LLVM vectorises it 8 rays wide. Measured on the tracer's own rays,
one thread (Cornell box, 36 triangles): 36-45 ns a ray for the closest hit against Embree's
8-ray packets' 80-115, 42-47 ns against 72-77 for occlusion; gap_room (56 triangles) 65-68
against 92 and 65 against 98; a whole uniform render 1.48x faster on the Cornell box and the
radiosity box (36), 1.16x on gap_room. The cost grows with the triangle count, Embree's with its
logarithm, hence the cut-off in renderer.accel.

float32 throughout (as Embree: the scene's vertices are float32, and float64 ran 4 lanes wide
at 2.3-2.9x the time). `fastmath` without nnan/ninf: a ray parallel to a triangle divides by a zero
determinant, and the inf/NaN that gives must fail the comparisons, as IEEE says it does.
Rays start at distance 0 (callers offset origins), as with Embree.

`tri` (9, T) float32: rows v0x v0y v0z e1x e1y e1z e2x e2y e2z (e1 = v1 - v0, e2 = v2 - v0).
"""
from __future__ import annotations

import numpy as np
from numba import int32, njit

BLOCK = 64  # rays per block: 8 float32 arrays of it stay in L1 while every triangle passes
_FAST = {"nsz", "arcp", "contract", "reassoc"}  # no nnan / ninf (module docstring)
_ZERO, _ONE, _INF = np.float32(0.0), np.float32(1.0), np.float32(np.inf)


@njit(cache=True, inline="always", fastmath=_FAST, error_model="numpy")
def _distance(ox, oy, oz, dx, dy, dz, v0x, v0y, v0z, e1x, e1y, e1z, e2x, e2y, e2z):
    """Moller-Trumbore: the distance along the ray to the triangle, inf where it misses (behind
    the origin, outside the triangle, or parallel: a zero determinant's inf/NaN fails every test).
    One return of a select, so the loops that inline it stay branch-free."""
    px = dy * e2z - dz * e2y
    py = dz * e2x - dx * e2z
    pz = dx * e2y - dy * e2x
    inv = _ONE / (e1x * px + e1y * py + e1z * pz)
    sx, sy, sz = ox - v0x, oy - v0y, oz - v0z
    u = (sx * px + sy * py + sz * pz) * inv
    qx = sy * e1z - sz * e1y
    qy = sz * e1x - sx * e1z
    qz = sx * e1y - sy * e1x
    v = (dx * qx + dy * qy + dz * qz) * inv
    tt = (e2x * qx + e2y * qy + e2z * qz) * inv
    hit = (u >= _ZERO) & (v >= _ZERO) & (u + v <= _ONE) & (tt > _ZERO)
    return tt if hit else _INF


@njit(cache=True, nogil=True, fastmath=_FAST, error_model="numpy", boundscheck=False)
def intersect_all(tri, org, d, out):
    """Closest hit of n rays: org, d (n,3) f32 -> out (n,) i32 triangle index, -1 on a miss."""
    n = org.shape[0]
    T = tri.shape[1]
    ox, oy, oz = np.empty(BLOCK, np.float32), np.empty(BLOCK, np.float32), np.empty(BLOCK, np.float32)
    dx, dy, dz = np.empty(BLOCK, np.float32), np.empty(BLOCK, np.float32), np.empty(BLOCK, np.float32)
    best, idx = np.empty(BLOCK, np.float32), np.empty(BLOCK, np.int32)
    for s in range(0, n, BLOCK):
        m = min(BLOCK, n - s)
        for j in range(m):
            ox[j], oy[j], oz[j] = org[s + j, 0], org[s + j, 1], org[s + j, 2]
            dx[j], dy[j], dz[j] = d[s + j, 0], d[s + j, 1], d[s + j, 2]
            best[j] = _INF
            idx[j] = -1
        for t in range(T):
            v0x, v0y, v0z = tri[0, t], tri[1, t], tri[2, t]
            e1x, e1y, e1z = tri[3, t], tri[4, t], tri[5, t]
            e2x, e2y, e2z = tri[6, t], tri[7, t], tri[8, t]
            ti = int32(t)
            for j in range(m):
                tt = _distance(ox[j], oy[j], oz[j], dx[j], dy[j], dz[j], v0x, v0y, v0z, e1x, e1y, e1z, e2x, e2y, e2z)
                hit = tt < best[j]
                best[j] = tt if hit else best[j]
                idx[j] = ti if hit else idx[j]
        for j in range(m):
            out[s + j] = idx[j]


@njit(cache=True, nogil=True, fastmath=_FAST, error_model="numpy", boundscheck=False)
def occluded_all(tri, org, d, tmax, out):
    """Occlusion of n segments: org, d (n,3) f32, tmax (n,) f32 -> out (n,) bool, True where a
    triangle lies between org and org + tmax * d (a segment with tmax <= 0 is free)."""
    n = org.shape[0]
    T = tri.shape[1]
    ox, oy, oz = np.empty(BLOCK, np.float32), np.empty(BLOCK, np.float32), np.empty(BLOCK, np.float32)
    dx, dy, dz = np.empty(BLOCK, np.float32), np.empty(BLOCK, np.float32), np.empty(BLOCK, np.float32)
    tm, occ = np.empty(BLOCK, np.float32), np.empty(BLOCK, np.int32)  # int32: a bool array would not vectorise
    for s in range(0, n, BLOCK):
        m = min(BLOCK, n - s)
        for j in range(m):
            ox[j], oy[j], oz[j] = org[s + j, 0], org[s + j, 1], org[s + j, 2]
            dx[j], dy[j], dz[j] = d[s + j, 0], d[s + j, 1], d[s + j, 2]
            tm[j] = tmax[s + j]
            occ[j] = 0
        for t in range(T):
            v0x, v0y, v0z = tri[0, t], tri[1, t], tri[2, t]
            e1x, e1y, e1z = tri[3, t], tri[4, t], tri[5, t]
            e2x, e2y, e2z = tri[6, t], tri[7, t], tri[8, t]
            for j in range(m):
                tt = _distance(ox[j], oy[j], oz[j], dx[j], dy[j], dz[j], v0x, v0y, v0z, e1x, e1y, e1z, e2x, e2y, e2z)
                hit = tt < tm[j]
                occ[j] = occ[j] | int32(hit)
        for j in range(m):
            out[s + j] = occ[j] != 0


def triangle_rows(vertices_f32: np.ndarray) -> np.ndarray:
    """(T,3,3) f32 vertices -> the kernels' (9, T) f32 rows v0, e1, e2 (edges in float64 first,
    then rounded once)."""
    v = np.asarray(vertices_f32, np.float64).reshape(-1, 3, 3)
    v0 = v[:, 0]
    return np.ascontiguousarray(np.concatenate([v0.T, (v[:, 1] - v0).T, (v[:, 2] - v0).T], axis=0), np.float32)
