"""No ray aimed at an edge two triangles share from a shared first vertex passes between them on
the brute-force backend: a quad's diagonal (as geometry builds quads, and as a mesh's faces
[0,1,2], [3,0,2] give it), every diagonal of the Cornell box's walls and boxes. Closest hit and
occlusion. Before renderer.brute_kernels' shared edge functions, 10-19% of such rays went through.

Rays are aimed in float64 at points of the edge (away from its ends) from 0.3-3 away on either
side, at least ~3 degrees off the triangles' plane (nearer edge-on, a float32 direction's own
rounding moves the crossing further than any test could tell apart); a ray passes if nothing
lies at or before the point aimed at."""
import numpy as np
import pytest

from renderer.accel import Accel
from renderer.brute_kernels import shared_first_vertex, triangle_rows
from renderer.geometry import quad_triangles
from renderer.scene import QuadShape
from tests.conftest import example_scene

N = 4000  # rays per edge and side


def skewed_quad() -> np.ndarray:
    """(2,3,3) f32: a parallelogram in no axis plane (in one, the tests' products are exact and a
    crack could not show)."""
    shape = QuadShape(type="quad", corner=(0.3, -0.7, 0.11), edge_u=(1.7, 0.2, 0.05), edge_v=(-0.1, 1.3, 0.4),
                      material="m")
    return quad_triangles(shape).astype(np.float32)


def as_mesh_faces(tris: np.ndarray) -> np.ndarray:
    """The same quad as a mesh with faces [0,1,2], [3,0,2] (the Cornell box's boxes): its second
    triangle's first vertex is not on the diagonal."""
    q = np.stack([tris[0, 0], tris[0, 1], tris[0, 2], tris[1, 2]])
    return np.ascontiguousarray(np.stack([q[[0, 1, 2]], q[[3, 0, 2]]]))


def diagonals(tris: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(a, b, normal) float64 of every edge that exactly two coplanar triangles share."""
    out, seen = [], {}
    for t, tri in enumerate(tris):
        for i in range(3):
            a, b = tri[i], tri[(i + 1) % 3]
            key = tuple(sorted([tuple(a), tuple(b)]))
            if key in seen:
                u = tris[seen[key]].astype(np.float64)
                n = np.cross(u[1] - u[0], u[2] - u[0])
                n2 = np.cross(*(tri[1:].astype(np.float64) - tri[0]))
                if abs(n @ n2) > 0.999 * np.linalg.norm(n) * np.linalg.norm(n2):
                    out.append((a.astype(np.float64), b.astype(np.float64), n / np.linalg.norm(n)))
            else:
                seen[key] = t
    return out


def rays_at(a, b, normal, side: float, seed: int):
    """N rays at points of edge a-b from the `side` (+1, -1) of the plane: f32 origins, unit
    directions, and the float64 distance to the point."""
    rng = np.random.default_rng(seed)
    tgt = a + (0.05 + 0.9 * rng.random(N))[:, None] * (b - a)
    d = rng.normal(size=(N, 3))
    d -= np.outer(d @ normal, normal)  # in the plane, then tilted off it by 3-90 degrees
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    el = np.radians(3 + 87 * rng.random(N) ** 2)
    toward = -side * normal
    d = np.cos(el)[:, None] * d + np.sin(el)[:, None] * toward
    org = (tgt - (0.3 + 2.7 * rng.random(N))[:, None] * d).astype(np.float32)
    d = d.astype(np.float32)
    dist = np.einsum("ij,ij->i", tgt - org, d.astype(np.float64))
    return org, d, dist


def passes_through(acc: Accel, tris: np.ndarray, org, d, dist) -> tuple[int, int]:
    """(closest-hit rays, occlusion segments) with nothing at or before the point aimed at."""
    hit = acc.intersect(org, d)
    h = np.maximum(hit, 0)
    v = tris.astype(np.float64)
    n = np.cross(v[h, 1] - v[h, 0], v[h, 2] - v[h, 0])
    t = np.einsum("ij,ij->i", v[h, 0] - org, n) / np.einsum("ij,ij->i", d, n)
    slack = 1e-5 * (1 + dist)
    closest = np.count_nonzero((hit < 0) | (t > dist + slack))
    occluded = np.count_nonzero(~acc.occluded(org, d, (dist + slack).astype(np.float32)))
    return closest, occluded


@pytest.mark.parametrize("order", ["quad", "mesh faces"])
def test_no_ray_passes_a_quads_diagonal(order):
    tris = skewed_quad() if order == "quad" else as_mesh_faces(skewed_quad())
    acc = Accel(tris, "brute")
    (a, b, n), = diagonals(tris)
    for k, side in enumerate((1.0, -1.0)):
        org, d, dist = rays_at(a, b, n, side, seed=11 + k)
        assert passes_through(acc, tris, org, d, dist) == (0, 0)


def test_no_ray_passes_the_cornell_boxs_diagonals():
    """The room's 5 walls and the light (seen from inside) and the two boxes' 12 faces (seen from
    outside, and from inside as a ray that got in would)."""
    tris = example_scene("cornell").vertices_f32
    acc = Accel(tris, "brute")
    edges = diagonals(tris)
    assert len(edges) == 18  # 6 room quads, 2 x 6 box faces
    bad = []
    for k, (a, b, n) in enumerate(edges):
        for j, side in enumerate((1.0, -1.0)):
            org, d, dist = rays_at(a, b, n, side, seed=100 + 2 * k + j)
            inside = np.all(np.abs(org) < 0.999, axis=1)  # the room's outside: nothing to hit first
            got = passes_through(acc, tris, org[inside], d[inside], dist[inside])
            if got != (0, 0):
                bad.append((k, side, got))
    assert bad == []


def test_quads_halves_share_their_first_vertex():
    """triangle_rows reorders a mesh quad's second triangle so that both start at an end of the
    diagonal (each triangle's vertices only rotated: the same triangle, the same winding)."""
    tris = as_mesh_faces(skewed_quad())
    rot = shared_first_vertex(tris)
    assert rot.tolist() == [0, 1]
    rows = triangle_rows(tris)
    np.testing.assert_array_equal(rows[0:3, 0], rows[0:3, 1])  # the same v0
    np.testing.assert_array_equal(rows[6:9, 0], rows[3:6, 1])  # the diagonal: e2 of one, e1 of the other
    assert shared_first_vertex(skewed_quad()).tolist() == [0, 0]  # geometry's quads already do
