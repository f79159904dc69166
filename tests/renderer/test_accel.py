"""The Embree packet backend answers every query as embreex does (same primitive ids, same
occlusion), for any ray count (packet tails); a segment of negative length counts as free. The
brute-force backend (small scenes) agrees with Embree but for rays through edges."""
import numpy as np
import pytest

from renderer.accel import (
    BRUTE_MAX_TRIANGLES,
    DEFAULT_BACKEND,
    Accel,
    backend_for,
    get_accel,
)
from renderer.geometry import compile_scene
from renderer.scene import load_scene
from tests.conftest import EXAMPLES


@pytest.fixture(scope="module")
def cornell_tris():
    return compile_scene(load_scene(EXAMPLES / "cornell.json")).vertices_f32


def test_packets_is_the_default_backend():
    assert DEFAULT_BACKEND == "packets"


def test_unknown_backend_is_refused(cornell_tris):
    with pytest.raises(ValueError, match="unknown accel backend"):
        Accel(cornell_tris, backend="optix")


def rays_inside(tris, n: int, seed: int):
    """n random rays from points inside the scene's bounding box, f32 origins and unit directions."""
    rng = np.random.default_rng(seed)
    pts = tris.reshape(-1, 3)
    lo, hi = pts.min(0), pts.max(0)
    org = (lo + (hi - lo) * (0.02 + 0.96 * rng.random((n, 3)))).astype(np.float32)
    d = rng.normal(size=(n, 3))
    d = (d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)).astype(np.float32)
    return rng, org, d, lo, hi


@pytest.mark.parametrize("n", [0, 1, 7, 8, 9, 1000, 4099])
def test_packets_match_embreex(cornell_tris, n):
    rng, org, d, lo, hi = rays_inside(cornell_tris, n, n)
    fast, ref = Accel(cornell_tris, "packets"), Accel(cornell_tris, "embreex")
    hit = fast.intersect(org, d)
    assert hit.dtype == np.int32 and hit.shape == (n,)
    np.testing.assert_array_equal(hit, ref.intersect(org, d))
    if n:
        assert 0 < np.count_nonzero(hit >= 0)  # inside the closed box most rays hit
    tmax = (rng.random(n) * (hi - lo).max()).astype(np.float32)
    tmax[::5] = -1.0  # segments of negative length: nothing lies on them
    occ = fast.occluded(org, d, tmax.copy())
    assert occ.dtype == np.bool_ and occ.shape == (n,)
    # embreex calls a segment it did not trace blocked; the tracer never asks (it drops them first)
    traced = tmax >= 0
    np.testing.assert_array_equal(occ[traced], ref.occluded(org, d, tmax.copy())[traced])
    assert not occ[::5].any()


def plane_distance(sc, t: np.ndarray, org: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Distance along each ray to the plane of its triangle t (0 where t = -1: a miss)."""
    tt = np.maximum(t, 0)
    n = sc.normal[tt]
    dist = np.einsum("ij,ij->i", sc.v0[tt] - org, n) / np.einsum("ij,ij->i", d, n)
    return np.where(t >= 0, dist, 0.0)


@pytest.mark.parametrize("scene", ["cornell", "gap_room"])
@pytest.mark.parametrize("n", [0, 1, 63, 64, 65, 20_000])
def test_brute_force_matches_embree_but_for_edges(scene, n):
    """Every ray of a block and of a block's tail (BLOCK = 64) gets Embree's answer: the same
    triangle, or one at the same distance (gap_room's walls overlap, coplanar: either is the
    hit), except the rare ray through an edge or corner, which float32 gives to either side (at
    most 1 in 2000)."""
    sc = compile_scene(load_scene(EXAMPLES / f"{scene}.json"))
    tris = sc.vertices_f32
    rng, org, d, lo, hi = rays_inside(tris, n, 7 + n)
    brute, ref = Accel(tris, "brute"), Accel(tris, "packets")
    hit = brute.intersect(org, d)
    assert hit.dtype == np.int32 and hit.shape == (n,)
    other = ref.intersect(org, d)
    a, b = plane_distance(sc, hit, org, d), plane_distance(sc, other, org, d)
    tie = (hit >= 0) & (other >= 0) & (np.abs(a - b) <= 1e-5 * np.maximum(np.abs(b), 1e-3))
    assert np.count_nonzero((hit != other) & ~tie) <= n // 2000
    tmax = (rng.random(n) * (hi - lo).max()).astype(np.float32)
    tmax[::5] = -1.0
    occ = brute.occluded(org, d, tmax.copy())
    assert occ.dtype == np.bool_ and occ.shape == (n,)
    assert np.count_nonzero(occ != ref.occluded(org, d, tmax.copy())) <= n // 2000
    assert not occ[::5].any()
    if n >= 1000:  # the queries are not trivial: most rays hit, some segments are blocked, some not
        assert np.mean(hit >= 0) > 0.5 and 0.05 < np.mean(occ[tmax > 0]) < 0.95


def test_small_scenes_get_the_brute_force_and_large_ones_embree():
    assert backend_for(36) == backend_for(BRUTE_MAX_TRIANGLES) == "brute"
    assert backend_for(BRUTE_MAX_TRIANGLES + 1) == DEFAULT_BACKEND
    assert get_accel(compile_scene(load_scene(EXAMPLES / "cornell.json"))).backend == "brute"
    assert get_accel(compile_scene(load_scene(EXAMPLES / "mountain_low.json"))).backend == DEFAULT_BACKEND


@pytest.mark.parametrize("backend", ["packets", "embreex", "brute"])
def test_a_scene_without_triangles_misses_everything(backend):
    acc = Accel(np.zeros((0, 3, 3), np.float32), backend)
    org = np.zeros((9, 3), np.float32)
    d = np.tile(np.float32([0, 0, 1]), (9, 1))
    np.testing.assert_array_equal(acc.intersect(org, d), -1)
    assert not acc.occluded(org, d, np.ones(9, np.float32)).any()


def test_packets_keep_every_triangle_of_a_large_mesh():
    """A vertical ray through each triangle's centroid of a height grid hits that triangle.

    The index buffer used to be copied from a numpy temporary already freed: on meshes past
    numpy's small-block cache (here ~100 KB of indices) the allocator's free-list pointers
    overwrote the first indices, and triangles 0-2 were missing from the BVH in most builds
    (not all: which depended on the process's allocation history)."""
    from renderer.heightfield import grid_mesh

    heights = np.random.default_rng(5).random((65, 65))
    vertices, faces = grid_mesh(heights, (0.0, 0.0, 0.0), (10.0, 10.0))
    tris = vertices[faces].astype(np.float32)
    above = tris.mean(axis=1).astype(np.float32)
    above[:, 1] = 5.0
    down = np.tile(np.float32([0, -1, 0]), (tris.shape[0], 1))
    for _ in range(3):  # each build copies the buffers anew
        hit = Accel(tris, "packets").intersect(above, down)
        np.testing.assert_array_equal(hit, np.arange(tris.shape[0], dtype=np.int32))
