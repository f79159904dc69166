"""Next-event estimation towards a light seen at a grazing angle, against the closed-form answer.

Regression test for examples/gap_room.json rendering 3.9% darker than Mitsuba 3: the shadow ray
started at the surface point offset by eps along its normal but kept the direction (and length
minus 2 eps) of the un-offset point, so a ray towards a light parallel to the surface and seen at
cos_l < ~1/2 met the light's own plane eps / cos_l early and counted as blocked. The floor below
a low, small panel is lit only at such angles: NEE found (almost) nothing there.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from renderer.geometry import compile_scene
from renderer.scene import load_scene
from renderer.tasks import merge_results, run_tasks, uniform_tasks
from renderer.tracer import TraceSettings

ALBEDO, EMISSION = 0.5, 10.0
HEIGHT, HALF = 0.1, 0.25  # the panel: [-HALF, HALF]^2 in x, z at y = HEIGHT, facing down
SPOT = 0.6  # the camera looks straight down at the floor around (SPOT, 0, 0): cos_l in 0.12 .. 0.28
CAM_Y, VFOV, SIZE = 0.05, 10.0, 4


def grazing_scene() -> dict:
    """A large floor, a small downward panel just above it, a camera between them looking down
    at a floor spot beside the panel (max_depth 2: direct light only)."""
    return {
        "camera": {"position": [SPOT, CAM_Y, 0.0], "look_at": [SPOT, 0.0, 0.0], "up": [0.0, 0.0, -1.0],
                   "vfov_deg": VFOV, "width": SIZE, "height": SIZE},
        "materials": {"floor": {"albedo": [ALBEDO] * 3},
                      "panel": {"albedo": [0.0] * 3, "emission": [EMISSION] * 3}},
        "shapes": [
            {"type": "quad", "corner": [-2, 0, -2], "edge_u": [0, 0, 4], "edge_v": [4, 0, 0], "material": "floor"},
            {"type": "quad", "corner": [-HALF, HEIGHT, -HALF], "edge_u": [2 * HALF, 0, 0],
             "edge_v": [0, 0, 2 * HALF], "material": "panel"},
        ],
        "max_depth": 2,
    }


def _corner_view_factor(x: np.ndarray, z: np.ndarray) -> np.ndarray:
    """View factor from a floor point to the parallel rectangle [0, x] x [0, z] at height 1 above
    it (signed: odd in x and in z, so rectangles anywhere follow by inclusion-exclusion)."""
    ax, az = np.sqrt(1 + x * x), np.sqrt(1 + z * z)
    return (x / ax * np.arctan(z / ax) + z / az * np.arctan(x / az)) / (2 * math.pi)


def panel_view_factor(px: np.ndarray, pz: np.ndarray) -> np.ndarray:
    """View factor from floor points (px, 0, pz) to the panel (closed form)."""
    x1, x2 = (-HALF - px) / HEIGHT, (HALF - px) / HEIGHT
    z1, z2 = (-HALF - pz) / HEIGHT, (HALF - pz) / HEIGHT
    f = _corner_view_factor
    return f(x2, z2) - f(x1, z2) - f(x2, z1) + f(x1, z1)


def expected_image() -> np.ndarray:
    """(SIZE * SIZE,) pixel means: albedo * emission * view factor, averaged over each pixel's
    square floor footprint (Gauss-Legendre, 8 x 8 nodes per pixel), row-major, row 0 = top."""
    half = CAM_Y * math.tan(math.radians(VFOV) / 2)  # the image plane is parallel to the floor
    nodes, weights = np.polynomial.legendre.leggauss(8)
    out = np.empty((SIZE, SIZE))
    for row in range(SIZE):
        for col in range(SIZE):
            # the camera's right is +x and its up -z: image row 0 (top) lies at z = -half
            a = (col + 0.5 * (1 + nodes)) / SIZE * 2 - 1
            b = 1 - (row + 0.5 * (1 + nodes)) / SIZE * 2
            X, Z = np.meshgrid(SPOT + a * half, -b * half, indexing="ij")
            out[row, col] = np.einsum("i,j,ij->", weights, weights, panel_view_factor(X, Z)) / 4
    return ALBEDO * EMISSION * out.ravel()


def test_view_factor_matches_quadrature():
    """The closed form against a direct midpoint sum of cos_x cos_l / (pi d^2) over the panel."""
    n = 400
    s = (np.arange(n) + 0.5) / n * 2 * HALF - HALF
    X, Z = np.meshgrid(s, s)
    for px, pz in ((SPOT, 0.0), (0.0, 0.0), (0.3, -0.4)):
        d2 = (X - px) ** 2 + (Z - pz) ** 2 + HEIGHT ** 2
        direct = np.sum(HEIGHT ** 2 / (math.pi * d2 ** 2)) * (2 * HALF / n) ** 2
        assert panel_view_factor(np.array(px), np.array(pz)) == pytest.approx(direct, rel=1e-4)


def test_nee_sees_a_light_at_a_grazing_angle():
    scene = compile_scene(load_scene(grazing_scene()))
    tasks = uniform_tasks(SIZE, SIZE, 4096)
    sums, _ = merge_results(SIZE * SIZE, tasks, run_tasks(scene, tasks, seed=7, settings=TraceSettings(max_depth=2)))
    want = expected_image()
    got = sums.sum_rgb.mean(axis=1) / sums.count
    se = np.sqrt(sums.variance() / sums.count)
    # every pixel within noise of the closed form; the bug gave ~0.2% of it (only the BSDF-sampled,
    # MIS-weighted part survived)
    assert np.all(np.abs(got - want) < 5 * se + 1e-3 * want), (got / want, se / want)
    total_se = np.sqrt(np.sum(se ** 2)) / want.sum()
    assert got.sum() / want.sum() == pytest.approx(1.0, abs=4 * total_se + 1e-3)
