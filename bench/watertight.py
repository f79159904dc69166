"""Rays through the edges two triangles share, per backend: cracks per million rays.

    python -m bench.watertight [--rays 1048576] [--scene mountain_low]

1. A quad's diagonal: a skewed parallelogram (in no axis plane), as geometry builds quads and as a
   mesh's faces [0,1,2], [3,0,2] (the Cornell box's boxes), rays aimed in float64 at points of
   the diagonal from 0.5-3 (near) or 10-50 (far) away, in any direction or grazing (elevation
   under 5 degrees). A crack: the closest hit misses, or the segment to just past the point is
   free, although the float32 ray's exact crossing lies inside the quad (1e-3 of it from its
   outer edges, at least 1e-4 rad off its plane).
2. A mesh's shared edges (--scene, default the low mountain's heightfield; Embree only, the brute
   force is for <= 64 triangles): rays from above at points of edges two triangles share, split
   by whether the two triangles start at the same end of it (a grid cell's diagonal) or not (the
   cells' sides); only rays that cross the surface there (both triangles' planes from the same
   side, neither within 3 degrees of edge-on). A crack: the closest hit lies beyond the point on
   another triangle (or nothing is hit), or the segment to just past it is free.

Backends: renderer.accel's "brute" and "packets" (robust off), and embreex with robust on.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from renderer.accel import Accel
from renderer.geometry import compile_scene, quad_triangles
from renderer.scene import QuadShape, load_scene

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


class RobustEmbree:
    """embreex's scene with robust on: Embree's watertight intersector."""

    def __init__(self, tris):
        self.s = rtcore_scene.EmbreeScene(robust=True)
        TriangleMesh(self.s, np.ascontiguousarray(tris, np.float32))

    def intersect(self, o, d):
        return np.asarray(self.s.run(o, d), np.int32)

    def occluded(self, o, d, tmax):
        return np.asarray(self.s.run(o, d, dists=tmax, query="OCCLUDED")) != -1


def backend(tris, name):
    return RobustEmbree(tris) if name == "robust" else Accel(tris, name)


def _bary(T, o, d):
    """Barycentrics (of v0, v1, v2), distance and |sin elevation| of the rays' plane crossings."""
    v0, e1, e2 = T[0], T[1] - T[0], T[2] - T[0]
    nrm = np.cross(e1, e2)
    den = d @ nrm
    t = ((v0 - o) @ nrm) / den
    p = o + t[:, None] * d - v0
    G = np.array([[e1 @ e1, e1 @ e2], [e1 @ e2, e2 @ e2]])
    uv = np.linalg.solve(G, np.stack([p @ e1, p @ e2], 1).T).T
    return 1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1], t, np.abs(den) / np.linalg.norm(nrm)


def quad_probe(n: int, backends: list[str]) -> None:
    q = quad_triangles(QuadShape(type="quad", corner=(0.3, -0.7, 0.11), edge_u=(1.7, 0.2, 0.05),
                                 edge_v=(-0.1, 1.3, 0.4), material="m")).astype(np.float32)
    c = np.stack([q[0, 0], q[0, 1], q[0, 2], q[1, 2]])
    orders = {"quad": q, "mesh faces": np.ascontiguousarray(np.stack([c[[0, 1, 2]], c[[3, 0, 2]]]))}
    Q = q.astype(np.float64)
    a, b = Q[0, 0], Q[0, 2]
    nrm = np.cross(Q[0, 1] - a, b - a)
    nrm /= np.linalg.norm(nrm)
    for label, dist, grazing in (("near", (0.5, 3.0), False), ("near grazing", (0.5, 3.0), True),
                                 ("far", (10.0, 50.0), False), ("far grazing", (10.0, 50.0), True)):
        rng = np.random.default_rng(7)
        tgt = a + (0.01 + 0.98 * rng.random(n))[:, None] * (b - a)
        d = rng.normal(size=(n, 3))
        if grazing:
            d -= np.outer(d @ nrm, nrm)
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            el = np.radians(5) * rng.random(n) * rng.choice([-1, 1], n)
            d = np.cos(el)[:, None] * d + np.sin(el)[:, None] * nrm
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        r = dist[0] + (dist[1] - dist[0]) * rng.random(n)
        org = (tgt + r[:, None] * d).astype(np.float32)
        d = -d.astype(np.float32)
        o64, d64 = org.astype(np.float64), d.astype(np.float64)
        a0, a1, a2, ta, ela = _bary(Q[0], o64, d64)  # (q0 q1 q2): a1 is across the diagonal
        b0, b2, b3, tb, elb = _bary(Q[1], o64, d64)  # (q0 q2 q3): b3 is across it
        must = (((a1 >= 0) & (np.minimum(a0, a2) >= 1e-3) & (ta > 0) & (ela >= 1e-4))
                | ((b3 >= 0) & (np.minimum(b0, b2) >= 1e-3) & (tb > 0) & (elb >= 1e-4)))
        for order, tris in orders.items():
            for name in backends:
                acc = backend(tris, name)
                closest = np.count_nonzero((acc.intersect(org, d) < 0) & must)
                free = np.count_nonzero(~acc.occluded(org, d, (2 * r).astype(np.float32)) & must)
                m = must.sum() / 1e6
                print(f"quad diagonal, {order:10s} {label:12s} {name:8s} {must.sum():8d} rays: "
                      f"cracks/M closest {closest / m:9.2f}  occluded {free / m:9.2f}", flush=True)


def shared_edges(tris: np.ndarray):
    """Edges exactly two triangles share: endpoints (E,2,3) f64, the two triangles (E,2), and
    whether both triangles have one end of it as their first vertex (E,) bool."""
    e = np.stack([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]], axis=1).reshape(-1, 2, 3)
    a, b = e[:, 0].astype(np.float64), e[:, 1].astype(np.float64)
    diff = a - b
    first = diff[np.arange(len(diff)), np.argmax(diff != 0, axis=1)] < 0  # a before b, lexicographically
    lo, hi = np.where(first[:, None], a, b), np.where(first[:, None], b, a)
    key = np.ascontiguousarray(np.concatenate([lo, hi], 1)).view(np.dtype((np.void, 48)))[:, 0]
    _, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    keep = np.flatnonzero(cnt[inv] == 2)
    order = keep[np.argsort(inv[keep], kind="stable")]
    ra, rb = order[0::2], order[1::2]
    ta, tb = ra // 3, rb // 3
    v0a, v0b = tris[ta, 0].astype(np.float64), tris[tb, 0].astype(np.float64)
    same = np.all(v0a == v0b, axis=1) & (np.all(v0a == lo[ra], axis=1) | np.all(v0a == hi[ra], axis=1))
    return np.stack([lo[ra], hi[ra]], 1), np.stack([ta, tb], 1), same


def mesh_probe(scene_name: str, n: int, backends: list[str]) -> None:
    sc = compile_scene(load_scene(EXAMPLES / f"{scene_name}.json"))
    tris = sc.vertices_f32
    E, P, same = shared_edges(tris)
    accs = {name: backend(tris, name) for name in backends if name != "brute"}
    for label, el_range in (("steep 20-90 deg", (20, 90)), ("grazing 1-10 deg", (1, 10))):
        rng = np.random.default_rng(50)
        k = rng.integers(0, len(E), n)
        tgt = E[k, 0] + (0.02 + 0.96 * rng.random(n))[:, None] * (E[k, 1] - E[k, 0])
        az, el = 2 * np.pi * rng.random(n), np.radians(rng.uniform(*el_range, n))
        down = np.stack([np.cos(el) * np.cos(az), -np.sin(el), np.cos(el) * np.sin(az)], 1)
        org = (tgt - rng.uniform(0.5, 3.0, n)[:, None] * down).astype(np.float32)
        d = down.astype(np.float32)
        L = np.einsum("ij,ij->i", tgt - org, d.astype(np.float64))
        ca = np.einsum("ij,ij->i", sc.normal[P[k, 0]], down)
        cb = np.einsum("ij,ij->i", sc.normal[P[k, 1]], down)
        crosses = (ca * cb > 0) & (np.abs(ca) > 0.05) & (np.abs(cb) > 0.05)
        slack = 1e-4 * (1 + L)
        for name, acc in accs.items():
            h = acc.intersect(org, d)
            hh = np.maximum(h, 0)
            t = np.einsum("ij,ij->i", sc.v0[hh] - org, sc.normal[hh]) / np.einsum("ij,ij->i", d, sc.normal[hh])
            through = (h < 0) | ((h != P[k, 0]) & (h != P[k, 1]) & (t > L + slack))
            free = ~acc.occluded(org, d, (L + slack).astype(np.float32))
            for kind, sel in (("from a shared v0", crosses & same[k]), ("other", crosses & ~same[k])):
                m = sel.sum() / 1e6
                c, o = np.count_nonzero(through & sel) / m, np.count_nonzero(free & sel) / m
                print(f"{scene_name} edges {kind:16s} {label:17s} {name:8s} {sel.sum():8d} rays: cracks/M "
                      f"closest {c:9.2f}  occluded {o:9.2f}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rays", type=int, default=1 << 20, help="rays per case")
    ap.add_argument("--scene", default="mountain_low", help="the mesh of part 2 (an examples/ name)")
    ap.add_argument("--backends", default="brute,packets,robust")
    args = ap.parse_args()
    names = args.backends.split(",")
    quad_probe(args.rays, names)
    mesh_probe(args.scene, args.rays, names)


if __name__ == "__main__":
    main()
