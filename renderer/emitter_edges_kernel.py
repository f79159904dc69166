"""The numba kernel of renderer.emitter_edges: the pixels an area emitter's outline crosses."""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from .camera import image_position

# screen-space step along a projected edge, pixels. A pixel the segment passes through holds a
# chord of it, whose midpoint is within STEP_PX / 2 of a step point (the segment's ends are
# steps): so every pixel within STEP_PX of a step point is marked CROSSED, a superset of the
# pixels the outline crosses, however short their chord; a pixel marked NEAR alone is one of
# their 8 neighbours that no outline crosses, so this emitter covers none of it or all of it
STEP_PX = 0.25
NEAR, CROSSED = 1, 2  # mask values (0: neither)


@njit(cache=True, inline="always")
def _mark(mask, x, y, width, height):
    """The 3 x 3 pixels around the point (x, y): CROSSED those within STEP_PX of it, NEAR the rest."""
    ix, iy = int(math.floor(x)), int(math.floor(y))
    for yy in range(iy - 1, iy + 2):
        for xx in range(ix - 1, ix + 2):
            if 0 <= xx < width and 0 <= yy < height:
                gx = max(xx - x, 0.0, x - (xx + 1.0))
                gy = max(yy - y, 0.0, y - (yy + 1.0))
                kind = CROSSED if gx * gx + gy * gy <= STEP_PX * STEP_PX else NEAR
                if mask[yy * width + xx] < kind:
                    mask[yy * width + xx] = kind


@njit(cache=True, nogil=True)
def mark_outlines(v0, e1, e2, normal, two_sided_tri, tris, pos, fwd, right, up, tan_h, tan_v,
                  width, height, z_near, mask):
    """Mark mask (width * height,) int8 where the outline of an emitting triangle that faces the
    camera (or emits on both sides) crosses a pixel (CROSSED: those pixels and maybe a few beside
    them, see STEP_PX) or one of its 8 neighbours (NEAR); 0 is left where neither.

    v0, e1, e2, normal (T, 3) float64 (renderer.compiled); two_sided_tri (T,) bool; tris (E,)
    int32 the emitting triangles; pos .. up (3,) the camera frame; z_near > 0 world units: each
    edge is clipped to depth >= z_near before it is projected, then to the screen (a margin of a
    pixel) so that its walk is at most (width + height) / STEP_PX steps long."""
    for k in range(tris.shape[0]):
        t = tris[k]
        fx = pos[0] - v0[t, 0]
        fy = pos[1] - v0[t, 1]
        fz = pos[2] - v0[t, 2]
        if not two_sided_tri[t] and fx * normal[t, 0] + fy * normal[t, 1] + fz * normal[t, 2] <= 0.0:
            continue  # its back faces the camera: it emits nothing the camera sees
        cx = np.empty(3)
        cy = np.empty(3)
        cz = np.empty(3)
        for c in range(3):
            cx[c] = v0[t, 0] + (e1[t, 0] if c == 1 else 0.0) + (e2[t, 0] if c == 2 else 0.0)
            cy[c] = v0[t, 1] + (e1[t, 1] if c == 1 else 0.0) + (e2[t, 1] if c == 2 else 0.0)
            cz[c] = v0[t, 2] + (e1[t, 2] if c == 1 else 0.0) + (e2[t, 2] if c == 2 else 0.0)
        for a in range(3):
            b = (a + 1) % 3
            za = (cx[a] - pos[0]) * fwd[0] + (cy[a] - pos[1]) * fwd[1] + (cz[a] - pos[2]) * fwd[2]
            zb = (cx[b] - pos[0]) * fwd[0] + (cy[b] - pos[1]) * fwd[1] + (cz[b] - pos[2]) * fwd[2]
            if za < z_near and zb < z_near:
                continue
            s0, s1 = 0.0, 1.0  # the part of the segment a -> b at depth >= z_near
            if za < z_near:
                s0 = (z_near - za) / (zb - za)
            elif zb < z_near:
                s1 = (z_near - za) / (zb - za)
            xa, ya = image_position(cx[a] + s0 * (cx[b] - cx[a]), cy[a] + s0 * (cy[b] - cy[a]),
                                    cz[a] + s0 * (cz[b] - cz[a]), pos, fwd, right, up, tan_h, tan_v, width, height)
            xb, yb = image_position(cx[a] + s1 * (cx[b] - cx[a]), cy[a] + s1 * (cy[b] - cy[a]),
                                    cz[a] + s1 * (cz[b] - cz[a]), pos, fwd, right, up, tan_h, tan_v, width, height)
            # Liang-Barsky: the part inside [-1, width + 1] x [-1, height + 1]
            lo, hi = 0.0, 1.0
            dx, dy = xb - xa, yb - ya
            inside = True
            for p, q in ((-dx, xa + 1.0), (dx, width + 1.0 - xa), (-dy, ya + 1.0), (dy, height + 1.0 - ya)):
                if p == 0.0:
                    if q < 0.0:
                        inside = False
                elif p < 0.0:
                    lo = max(lo, q / p)
                else:
                    hi = min(hi, q / p)
            if not inside or lo > hi or not (math.isfinite(lo) and math.isfinite(hi)):
                continue
            length = math.sqrt(dx * dx + dy * dy) * (hi - lo)
            steps = int(math.ceil(length / STEP_PX)) + 1
            for i in range(steps + 1):
                s = lo + (hi - lo) * i / steps
                _mark(mask, xa + s * dx, ya + s * dy, width, height)
