"""Fractal terrain by spectral synthesis, as a regular grid mesh with +y up.

The fractal is white Gaussian noise whose 2-D spectrum is multiplied by 1/f^beta (f = radial
frequency in cycles per sample), transformed back with numpy's FFT: a fractional Brownian surface
with Hurst exponent H = beta - 1 when 1 < beta < 2. A small beta keeps the high frequencies (a rough,
"high-frequency" mountain); a large beta leaves mostly the lowest ones (a smooth, "low-frequency"
mountain). The same seed and resolution give the same terrain on every machine (numpy's
`default_rng` and FFT are deterministic).
"""
from __future__ import annotations

import numpy as np

from renderer.scene import HeightfieldShape

# The mountain's dome carries this share of the height, the fractal the rest: enough dome that the
# rough terrain still reads as one mountain against the sky.
DOME_SHARE = 0.3


def fractal_heights(n: int, beta: float, seed: int) -> np.ndarray:
    """(n, n) float64 fractal in [0, 1] (min 0, max 1), rows along z, columns along x.

    The field is periodic with period n samples; `beta` is the amplitude spectral exponent."""
    if n < 2:
        raise ValueError(f"need at least 2 samples per side, got {n}")
    rng = np.random.default_rng(seed)
    spectrum = np.fft.rfft2(rng.standard_normal((n, n)))
    fz = np.fft.fftfreq(n)[:, None]
    fx = np.fft.rfftfreq(n)[None, :]
    f = np.hypot(fz, fx)
    f[0, 0] = np.inf  # drop the mean: the normalisation below sets the offset anyway
    h = np.fft.irfft2(spectrum * f ** (-beta), s=(n, n))
    span = h.max() - h.min()
    if span <= 0.0:
        return np.zeros((n, n))
    return (h - h.min()) / span


def mountain_dome(n: int) -> np.ndarray:
    """(n, n) smooth bump: 1 at the centre, 0 (with zero slope) on and outside the inscribed circle."""
    t = np.linspace(-1.0, 1.0, n)
    r = np.minimum(np.hypot(t[:, None], t[None, :]), 1.0)
    return np.cos(0.5 * np.pi * r) ** 2


def terrain_heights(resolution: int, beta: float, seed: int, mountain: bool = True) -> np.ndarray:
    """(resolution+1, resolution+1) heights in [0, 1] with max 1: the fractal alone, or (mountain)
    the fractal riding on `mountain_dome` and faded out towards the border."""
    n = resolution + 1
    fractal = fractal_heights(n, beta, seed)
    if not mountain:
        return fractal
    dome = mountain_dome(n)
    # the fractal is scaled by the dome too, so the border is flat at height 0 and the terrain meets
    # the base plane without a cliff
    h = dome * (DOME_SHARE + (1.0 - DOME_SHARE) * fractal)
    return h / h.max()


def grid_mesh(heights: np.ndarray, center, size) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate a height grid.

    heights: (nz, nx) world-unit heights above center[1]; row j at z = center.z - size[1]/2 + j dz,
    column i at x = center.x - size[0]/2 + i dx. Returns vertices (nz*nx, 3) float64 and faces
    (2 (nz-1)(nx-1), 3) int64, wound so cross(v1 - v0, v2 - v0) has y > 0 (normals point up)."""
    nz, nx = heights.shape
    cx, cy, cz = (float(c) for c in center)
    x = cx - 0.5 * size[0] + np.linspace(0.0, size[0], nx)
    z = cz - 0.5 * size[1] + np.linspace(0.0, size[1], nz)
    xx, zz = np.meshgrid(x, z)  # (nz, nx)
    vertices = np.stack([xx, cy + heights, zz], axis=-1).reshape(-1, 3)

    idx = np.arange(nz * nx).reshape(nz, nx)
    p00 = idx[:-1, :-1].ravel()
    p10 = idx[:-1, 1:].ravel()  # +x
    p01 = idx[1:, :-1].ravel()  # +z
    p11 = idx[1:, 1:].ravel()
    # cross(+z, +x) = +y: each triangle goes first along +z, then towards +x
    tri_a = np.stack([p00, p01, p11], axis=1)
    tri_b = np.stack([p00, p11, p10], axis=1)
    faces = np.stack([tri_a, tri_b], axis=1).reshape(-1, 3).astype(np.int64)
    return vertices, faces


def heightfield_mesh(shape: HeightfieldShape) -> tuple[np.ndarray, np.ndarray]:
    """The mesh of a scene's heightfield shape: vertices (V, 3) float64, faces (F, 3) int64,
    F = 2 resolution^2."""
    h = terrain_heights(shape.resolution, shape.beta, shape.seed, shape.mountain) * shape.height
    return grid_mesh(h, shape.center, shape.size)
