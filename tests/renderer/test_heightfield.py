"""Spectral-synthesis terrain: determinism, spectrum, extent and up-facing winding."""
from __future__ import annotations

import numpy as np
import pytest

from renderer.heightfield import fractal_heights, grid_mesh, heightfield_mesh, terrain_heights
from renderer.scene import HeightfieldShape


def shape(**kw) -> HeightfieldShape:
    args = dict(type="heightfield", center=(1.0, -2.0, 3.0), size=(4.0, 6.0), height=1.5, resolution=32,
                beta=1.8, seed=7, material="rock")
    args.update(kw)
    return HeightfieldShape(**args)


def face_normals(vertices, faces):
    v = vertices[faces]
    return np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])


def test_same_seed_same_terrain_other_seed_other_terrain():
    a = fractal_heights(65, 1.8, seed=3)
    np.testing.assert_array_equal(a, fractal_heights(65, 1.8, seed=3))
    assert np.abs(a - fractal_heights(65, 1.8, seed=4)).max() > 0.1
    assert a.min() == 0.0 and a.max() == 1.0


@pytest.mark.parametrize("beta", [1.4, 2.2])
def test_power_spectrum_falls_as_f_to_minus_two_beta(beta):
    n = 256
    h = fractal_heights(n, beta, seed=11)
    power = np.abs(np.fft.fft2(h)) ** 2
    f = np.hypot(np.fft.fftfreq(n)[:, None], np.fft.fftfreq(n)[None, :])
    edges = np.geomspace(0.02, 0.35, 12)
    band = np.digitize(f, edges)
    centres = [np.sqrt(edges[k - 1] * edges[k]) for k in range(1, len(edges))]
    means = [power[band == k].mean() for k in range(1, len(edges))]
    slope = np.polyfit(np.log(centres), np.log(means), 1)[0]
    assert slope == pytest.approx(-2 * beta, abs=0.25)


def test_mesh_size_extent_and_heights():
    hf = shape()
    vertices, faces = heightfield_mesh(hf)
    assert vertices.shape == (33 * 33, 3) and faces.shape == (2 * 32 * 32, 3)
    assert faces.min() == 0 and faces.max() == len(vertices) - 1
    np.testing.assert_allclose(vertices[:, 0].min(), -1.0)
    np.testing.assert_allclose(vertices[:, 0].max(), 3.0)
    np.testing.assert_allclose(vertices[:, 2].min(), 0.0)
    np.testing.assert_allclose(vertices[:, 2].max(), 6.0)
    assert vertices[:, 1].min() >= -2.0 and vertices[:, 1].max() == pytest.approx(-0.5)


def test_mountain_meets_the_base_at_the_border():
    h = terrain_heights(64, 1.6, seed=5, mountain=True)
    border = np.concatenate([h[0], h[-1], h[:, 0], h[:, -1]])
    assert np.abs(border).max() < 1e-12 and h.max() == pytest.approx(1.0)
    assert h[32, 32] > 0.3  # the dome keeps the summit region high


@pytest.mark.parametrize("mountain", [True, False])
def test_every_face_points_up(mountain):
    vertices, faces = heightfield_mesh(shape(beta=1.2, mountain=mountain, height=5.0))
    n = face_normals(vertices, faces)
    assert (n[:, 1] > 0).all()


def test_grid_mesh_winding_on_a_flat_grid():
    vertices, faces = grid_mesh(np.zeros((3, 4)), center=(0, 0, 0), size=(3.0, 2.0))
    n = face_normals(vertices, faces)
    np.testing.assert_allclose(n / np.linalg.norm(n, axis=1)[:, None], [[0, 1, 0]] * len(faces))
    assert 0.5 * np.linalg.norm(n, axis=1).sum() == pytest.approx(6.0)


def test_low_beta_is_rougher_than_high_beta():
    def roughness(beta):  # mean |second difference|: blind to the smooth dome, sees the detail
        h = terrain_heights(128, beta, seed=1997)
        return np.abs(np.diff(h, 2, axis=0)).mean() + np.abs(np.diff(h, 2, axis=1)).mean()

    assert roughness(1.4) > 4 * roughness(2.2)  # the examples' high- and low-frequency mountains
