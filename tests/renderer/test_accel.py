"""The Embree packet backend answers every query as embreex does (same primitive ids, same
occlusion), for any ray count (packet tails); a segment of negative length counts as free."""
import numpy as np
import pytest

from renderer.accel import DEFAULT_BACKEND, Accel
from renderer.geometry import compile_scene
from renderer.scene import load_scene
from tests.conftest import EXAMPLES


@pytest.fixture(scope="module")
def cornell_tris():
    return compile_scene(load_scene(EXAMPLES / "cornell.json")).vertices_f32


def test_packets_is_the_default_backend():
    assert DEFAULT_BACKEND == "packets"


def test_unknown_backend_is_refused(cornell_tris):
    with pytest.raises(ValueError, match="unknown Embree backend"):
        Accel(cornell_tris, backend="optix")


@pytest.mark.parametrize("n", [0, 1, 7, 8, 9, 1000, 4099])
def test_packets_match_embreex(cornell_tris, n):
    rng = np.random.default_rng(n)
    pts = cornell_tris.reshape(-1, 3)
    lo, hi = pts.min(0), pts.max(0)
    org = (lo + (hi - lo) * (0.02 + 0.96 * rng.random((n, 3)))).astype(np.float32)
    d = rng.normal(size=(n, 3))
    d = (d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)).astype(np.float32)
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


@pytest.mark.parametrize("backend", ["packets", "embreex"])
def test_a_scene_without_triangles_misses_everything(backend):
    acc = Accel(np.zeros((0, 3, 3), np.float32), backend)
    org = np.zeros((9, 3), np.float32)
    d = np.tile(np.float32([0, 0, 1]), (9, 1))
    np.testing.assert_array_equal(acc.intersect(org, d), -1)
    assert not acc.occluded(org, d, np.ones(9, np.float32)).any()
