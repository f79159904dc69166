"""Numba kernels of the sparse round's block classes (renderer.sparse_pilot.corner_classes): the
camera rays through the block grid's corners, and which blocks an edge crosses and the materials
their corners see. Orchestration lives in renderer.sparse_pilot."""
from __future__ import annotations

import numpy as np
from numba import njit

from .camera import image_direction


@njit(cache=True, nogil=True)
def corner_rays(pos, fwd, right, up, tan_h, tan_v, width, height, b, cols, rows, origins, dirs):
    """The camera rays through the corners of a (cols x rows) grid of b x b pixel blocks, row by
    row ((rows + 1) (cols + 1) of them, corners past the image's edge clipped to it): origins,
    dirs ((rows + 1) (cols + 1), 3) float32, the directions unit (computed in float64), by the
    camera's mapping (renderer.camera.image_direction)."""
    q = 0
    inv_w, inv_h = 1.0 / width, 1.0 / height
    for j in range(rows + 1):
        yy = min(j * b, height)
        for i in range(cols + 1):
            dx, dy, dz = image_direction(min(i * b, width), yy, inv_w, inv_h, fwd, right, up, tan_h, tan_v)
            origins[q, 0], origins[q, 1], origins[q, 2] = pos[0], pos[1], pos[2]
            dirs[q, 0], dirs[q, 1], dirs[q, 2] = dx, dy, dz
            q += 1


@njit(cache=True, nogil=True)
def corner_edges(prim, dirs, pos, v0, normal, material, crease_cos, depth_ratio, edge, key, first):
    """The blocks of a (rows + 1) x (cols + 1) grid of corner rays (prim (.,) int32 the triangle
    each hit, -1 a miss; dirs (., 3) float32) an edge crosses (renderer.sparse_pilot.
    corner_classes): edge (rows, cols) bool; key (rows, cols, 4) int64, the set of materials (+ 1,
    0 the sky) at the block's corners: its distinct values ascending, then -1s (a tuple, not one
    integer in the base of the material count, which overflows int64 from 2^15.5 materials on: a
    scene may have any number); first (rows, cols) int64 the material (+ 1) at its top-left
    corner. A corner's distance is to its triangle's plane along its ray (float64)."""
    rows, cols = edge.shape
    n = prim.shape[0]
    mat = np.empty(n, np.int64)
    t = np.empty(n)
    for q in range(n):
        tri = prim[q]
        if tri < 0:
            mat[q], t[q] = 0, np.inf
            continue
        mat[q] = material[tri] + 1
        num = ((v0[tri, 0] - pos[0]) * normal[tri, 0] + (v0[tri, 1] - pos[1]) * normal[tri, 1]
               + (v0[tri, 2] - pos[2]) * normal[tri, 2])
        den = dirs[q, 0] * normal[tri, 0] + dirs[q, 1] * normal[tri, 1] + dirs[q, 2] * normal[tri, 2]
        d = abs(num / den) if den != 0.0 else np.inf
        t[q] = d if d == d else np.inf
    m = np.empty(4, np.int64)
    w = cols + 1
    for y in range(rows):
        for x in range(cols):
            c0 = y * w + x
            e = False
            for i in range(4):
                c = (y + i // 2) * w + x + i % 2
                m[i] = mat[c]
                if i == 0:
                    continue
                if mat[c] != mat[c0]:
                    e = True
                elif prim[c] >= 0 and prim[c0] >= 0:
                    a, b = prim[c], prim[c0]
                    cs = abs(normal[a, 0] * normal[b, 0] + normal[a, 1] * normal[b, 1] + normal[a, 2] * normal[b, 2])
                    lo, hi = min(t[c], t[c0]), max(t[c], t[c0])
                    if cs < crease_cos or hi > depth_ratio * lo:
                        e = True
            edge[y, x] = e
            first[y, x] = mat[c0]
            for i in range(1, 4):  # insertion sort of the four (np.sort here took ~0.2 us a block)
                v, j = m[i], i - 1
                while j >= 0 and m[j] > v:
                    m[j + 1] = m[j]
                    j -= 1
                m[j + 1] = v
            p, last = 0, -1
            for i in range(4):
                key[y, x, i] = -1
                if m[i] != last:
                    key[y, x, p] = m[i]
                    p += 1
                    last = m[i]
