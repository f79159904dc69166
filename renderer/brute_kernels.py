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

Watertight where two triangles share an edge from a shared first vertex v0 (the two triangles of
every quad, and of every face pair `triangle_rows` can order so): both barycentric tests compute
their edge's function as one expression, s.(d x e) (`_edge`), on the same float32 rows (the shared
v0 and edge vector), so the two triangles get the same number N for it and one tests N inv >= 0
where the other tests N inv <= 0: a ray through the edge hits at least one of them. The textbook
form (v = d.(s x e1) / det, t = e2.(s x e1) / det) rounds each triangle's test its own way: 10-19%
of the rays aimed at a quad's diagonal went through both (bench/watertight.py), 3 closest hits in
380 M queries of 24 uniform Cornell renders at 64 spp left the box there. The same arithmetic,
as fast (t from the plane's normal instead of s x e1; uniform renders +0.6-1.0%, within the
noise). v is never negated: with v = -N inv >= 0 the fastmath flags let LLVM round the two N
differently, and 10% of the rays at a skewed quad's diagonal went through (not without nsz).
Edges shared otherwise (a box's seams, a mesh's edges beyond the pairs) round as before, as
Embree's fast mode (robust off) rounds edges that do not start at a shared v0. Woop, Benthin and
Wald's watertight test (JCGT 2013) was 1.4-3.6x the kernel's time here (its per-ray axis
permutation splits a block's loop in three, or costs a select per vertex coordinate; its edge
functions must not be contracted to FMAs), a rounding-error tolerance on every edge test 1.2x
(+9% on a uniform Cornell render).

`tri` (12, T) float32: rows v0x v0y v0z e1x e1y e1z e2x e2y e2z nx ny nz (e1 = v1 - v0,
e2 = v2 - v0, n = e1 x e2 of the rounded edges; world units), vertices in `triangle_rows`' order.
"""
from __future__ import annotations

import numpy as np
from numba import int32, njit

BLOCK = 64  # rays per block: 8 float32 arrays of it stay in L1 while every triangle passes
_FAST = {"nsz", "arcp", "contract", "reassoc"}  # no nnan / ninf (module docstring)
_ZERO, _ONE, _INF = np.float32(0.0), np.float32(1.0), np.float32(np.inf)


@njit(cache=True, inline="always", fastmath=_FAST, error_model="numpy")
def _edge(sx, sy, sz, dx, dy, dz, ex, ey, ez):
    """(s.(d x e), d x e): the barycentric coordinate across edge e (from v0) times det. Both
    tests call this, so that an edge two triangles share from v0 gets one number in both
    (module docstring)."""
    px = dy * ez - dz * ey
    py = dz * ex - dx * ez
    pz = dx * ey - dy * ex
    return sx * px + sy * py + sz * pz, px, py, pz


@njit(cache=True, inline="always", fastmath=_FAST, error_model="numpy")
def _distance(ox, oy, oz, dx, dy, dz, v0x, v0y, v0z, e1x, e1y, e1z, e2x, e2y, e2z, nx, ny, nz):
    """Moller-Trumbore: the distance along the ray to the triangle, inf where it misses (behind
    the origin, outside the triangle, or parallel: a zero determinant's inf/NaN fails every test).
    u = s.(d x e2) / det, w = -v = s.(d x e1) / det, t = s.n / det (s = o - v0,
    det = e1.(d x e2) = -d.n). One return of a select, so the loops that inline it stay branch-free."""
    sx, sy, sz = ox - v0x, oy - v0y, oz - v0z
    nu, px, py, pz = _edge(sx, sy, sz, dx, dy, dz, e2x, e2y, e2z)
    nw, _, _, _ = _edge(sx, sy, sz, dx, dy, dz, e1x, e1y, e1z)
    inv = _ONE / (e1x * px + e1y * py + e1z * pz)
    u = nu * inv
    w = nw * inv
    tt = (sx * nx + sy * ny + sz * nz) * inv
    hit = (u >= _ZERO) & (w <= _ZERO) & (u - w <= _ONE) & (tt > _ZERO)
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
            nx, ny, nz = tri[9, t], tri[10, t], tri[11, t]
            ti = int32(t)
            for j in range(m):
                tt = _distance(ox[j], oy[j], oz[j], dx[j], dy[j], dz[j], v0x, v0y, v0z, e1x, e1y, e1z, e2x, e2y, e2z,
                               nx, ny, nz)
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
            nx, ny, nz = tri[9, t], tri[10, t], tri[11, t]
            for j in range(m):
                tt = _distance(ox[j], oy[j], oz[j], dx[j], dy[j], dz[j], v0x, v0y, v0z, e1x, e1y, e1z, e2x, e2y, e2z,
                               nx, ny, nz)
                hit = tt < tm[j]
                occ[j] = occ[j] | int32(hit)
        for j in range(m):
            out[s + j] = occ[j] != 0


def shared_first_vertex(vertices_f32: np.ndarray) -> np.ndarray:
    """(T,3,3) f32 vertices -> (T,) int rotation r: triangle t read as vertices r, r+1, r+2 (mod 3),
    its winding kept, so that triangles pair up on shared edges from a shared first vertex (the
    module docstring's watertight case). A greedy matching over edges shared by exactly two
    triangles (vertices equal to the bit), flattest pairs first, so a quad's halves pair with each
    other before either pairs across a seam; a pair keeps rotation 0 where it already shares v0."""
    v = np.ascontiguousarray(vertices_f32, np.float32).reshape(-1, 3, 3)
    T = v.shape[0]
    rot = np.zeros(T, np.int64)
    if T < 2:
        return rot
    _, vid = np.unique(v.reshape(-1, 3), axis=0, return_inverse=True)
    vid = vid.reshape(T, 3)
    edges: dict[tuple[int, int], list[int]] = {}
    for t in range(T):
        for i in range(3):
            a, b = vid[t, i], vid[t, (i + 1) % 3]
            edges.setdefault((min(a, b), max(a, b)), []).append(t)
    e = v[:, 1].astype(np.float64) - v[:, 0]
    normal = np.cross(e, v[:, 2].astype(np.float64) - v[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
    pairs = [(abs(float(normal[p[0]] @ normal[p[1]])), k, p) for k, p in edges.items() if len(p) == 2 and p[0] != p[1]]
    done = np.zeros(T, bool)
    for _, (a, b), (t, u) in sorted(pairs, key=lambda x: -x[0]):
        if done[t] or done[u]:
            continue
        # the shared endpoint that moves fewest of the pair's first vertices
        c = min((a, b), key=lambda x: int(vid[t, 0] != x) + int(vid[u, 0] != x))
        rot[t] = int(np.flatnonzero(vid[t] == c)[0])
        rot[u] = int(np.flatnonzero(vid[u] == c)[0])
        done[t] = done[u] = True
    return rot


def triangle_rows(vertices_f32: np.ndarray) -> np.ndarray:
    """(T,3,3) f32 vertices -> the kernels' (12, T) f32 rows v0, e1, e2, n (module docstring), each
    triangle's vertices rotated by shared_first_vertex (the same triangle, the same index)."""
    v = np.asarray(vertices_f32, np.float32).reshape(-1, 3, 3)
    r = shared_first_vertex(v)[:, None] + np.arange(3)[None, :]
    v = np.take_along_axis(v, (r % 3)[:, :, None], axis=1).astype(np.float64)
    v0 = v[:, 0]
    # edges in float64, rounded once; the normal from the rounded edges, so that t = s.n / det
    # is the plane distance of the triangle the tests see
    e1 = (v[:, 1] - v0).astype(np.float32).astype(np.float64)
    e2 = (v[:, 2] - v0).astype(np.float32).astype(np.float64)
    return np.ascontiguousarray(np.concatenate([v0.T, e1.T, e2.T, np.cross(e1, e2).T], axis=0), np.float32)
