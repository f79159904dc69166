"""The camera's mapping between image positions and directions (renderer.camera), and the rays
that use it: each camera sample lands in its own pixel, the sparse round's corner rays and the
emitter outlines' projection follow the same mapping."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from numba import njit

from renderer.block_classes_kernel import corner_rays
from renderer.camera import camera_rays, image_directions, image_position
from renderer.geometry import compile_scene
from renderer.scene import load_scene

EXAMPLES = Path(__file__).parents[2] / "examples"


def camera(width: int, height: int, vfov: float = 40.0):
    doc = json.loads((EXAMPLES / "cornell.json").read_text())
    doc["camera"].update(width=width, height=height, vfov_deg=vfov)
    doc["camera"]["look_at"] = [0.3, 0.9, -1.1]  # a camera not along an axis
    return compile_scene(load_scene(doc)).camera


@njit(cache=True)
def _positions(cam_args, points):
    pos, fwd, right, up, tan_h, tan_v, width, height = cam_args
    out = np.empty((points.shape[0], 2))
    for i in range(points.shape[0]):
        out[i, 0], out[i, 1] = image_position(points[i, 0], points[i, 1], points[i, 2], pos, fwd, right, up,
                                              tan_h, tan_v, width, height)
    return out


def positions(cam, points: np.ndarray) -> np.ndarray:
    """image_position of world points (n, 3): (n, 2) pixels."""
    f = lambda v: np.asarray(v, np.float64)  # noqa: E731
    args = (f(cam.position), f(cam.forward), f(cam.right), f(cam.up), float(cam.tan_half_h),
            float(cam.tan_half_v), int(cam.width), int(cam.height))
    return _positions(args, np.ascontiguousarray(points, np.float64))


@pytest.mark.parametrize("size", [(64, 48), (7, 31)])
def test_image_position_inverts_image_direction(size):
    cam = camera(*size)
    rng = np.random.default_rng(3)
    x = rng.uniform(-0.5, size[0] + 0.5, 500)
    y = rng.uniform(-0.5, size[1] + 0.5, 500)
    d = image_directions(cam, x, y)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    far = np.asarray(cam.position) + d * rng.uniform(0.1, 50.0, (500, 1))  # any distance along the ray
    got = positions(cam, far)
    np.testing.assert_allclose(got[:, 0], x, atol=1e-9)
    np.testing.assert_allclose(got[:, 1], y, atol=1e-9)


def test_the_image_centre_is_the_view_axis_and_its_edges_the_field_of_view():
    cam = camera(64, 48, vfov=40.0)
    c, top, left = image_directions(cam, np.array([32.0, 32.0, 0.0]), np.array([24.0, 0.0, 24.0]))
    np.testing.assert_allclose(c, np.asarray(cam.forward) / np.linalg.norm(cam.forward), atol=1e-12)
    assert np.degrees(np.arccos(c @ top)) == pytest.approx(20.0, abs=1e-9)  # half the vertical fov
    assert top @ np.asarray(cam.up) > 0 and left @ np.asarray(cam.right) < 0  # y down, x right
    assert np.tan(np.arccos(c @ left)) == pytest.approx(np.tan(np.radians(20.0)) * 64 / 48, rel=1e-9)


def test_every_camera_sample_lands_in_its_own_pixel():
    """The box filter: a sample of pixel p is a direction through p's square and no other."""
    cam = camera(13, 9)
    pixels = np.repeat(np.arange(13 * 9, dtype=np.int64), 40)
    samples = np.tile(np.arange(40, dtype=np.int64), 13 * 9)
    origins, dirs, _ = camera_rays(cam, 5, 1, pixels, samples)
    xy = positions(cam, origins.astype(np.float64) + dirs.astype(np.float64))
    col, row = pixels % 13, pixels // 13
    eps = 1e-4  # the directions are float32
    assert np.all((xy[:, 0] > col - eps) & (xy[:, 0] < col + 1 + eps))
    assert np.all((xy[:, 1] > row - eps) & (xy[:, 1] < row + 1 + eps))
    # and spread over the pixel: each pixel's 40 samples reach both halves both ways
    fx, fy = (xy[:, 0] - col).reshape(-1, 40), (xy[:, 1] - row).reshape(-1, 40)
    assert np.all((fx < 0.5).any(axis=1) & (fx > 0.5).any(axis=1) & (fy < 0.5).any(axis=1) & (fy > 0.5).any(axis=1))


def test_corner_rays_follow_the_camera_mapping():
    cam = camera(20, 14)
    b, cols, rows = 4, 5, 4  # 4 x 4 blocks, the last row of blocks cut by the image's edge
    k = (rows + 1) * (cols + 1)
    origins, dirs = np.empty((k, 3), np.float32), np.empty((k, 3), np.float32)
    f = lambda v: np.asarray(v, np.float64)  # noqa: E731
    corner_rays(f(cam.position), f(cam.forward), f(cam.right), f(cam.up), float(cam.tan_half_h),
                float(cam.tan_half_v), 20, 14, b, cols, rows, origins, dirs)
    j, i = np.divmod(np.arange(k), cols + 1)
    want = image_directions(cam, np.minimum(i * b, 20), np.minimum(j * b, 14))
    np.testing.assert_allclose(dirs, want, atol=1e-7)
    np.testing.assert_array_equal(origins, np.broadcast_to(np.asarray(cam.position, np.float32), (k, 3)))
