"""Sampling routines used by the kernels (numba, inlined): directions, triangles, cones.

All functions are pure; vectors are 3-tuples of float64 to keep them in registers.
"""
from __future__ import annotations

import math

from numba import njit

PI = math.pi
INV_PI = 1.0 / math.pi


@njit(cache=True, inline="always")
def onb(nx, ny, nz):
    """Orthonormal tangent frame (t, b) around unit n (Duff et al. 2017, branchless)."""
    sign = 1.0 if nz >= 0.0 else -1.0
    a = -1.0 / (sign + nz)
    b = nx * ny * a
    return (1.0 + sign * nx * nx * a, sign * b, -sign * nx), (b, sign + ny * ny * a, -ny)


@njit(cache=True, inline="always")
def sincos_2pi(v):
    """(cos 2 pi v, sin 2 pi v) for v in [0, 1), max error 1.4e-9.

    Branch-free polynomials (Taylor to degree 13/16 at the half angle, then the double-angle
    formulas), so numba can vectorise the loops that call it; libm's cos and sin cost ~35 ns per
    call in these kernels.
    """
    h = (v - 0.5) * math.pi  # half of the angle 2 pi v - pi, in [-pi/2, pi/2)
    h2 = h * h
    sh = h * (1.0 + h2 * (-1.0 / 6 + h2 * (1.0 / 120 + h2 * (-1.0 / 5040 + h2 * (
        1.0 / 362880 + h2 * (-1.0 / 39916800 + h2 / 6227020800.0))))))
    ch = 1.0 + h2 * (-0.5 + h2 * (1.0 / 24 + h2 * (-1.0 / 720 + h2 * (1.0 / 40320 + h2 * (
        -1.0 / 3628800 + h2 * (1.0 / 479001600 - h2 / 87178291200.0))))))
    return sh * sh - ch * ch, -2.0 * sh * ch  # cos and sin of (2 h + pi)


@njit(cache=True, inline="always")
def cosine_hemisphere(u, v, nx, ny, nz):
    """Cosine-weighted direction around unit n; returns (dx, dy, dz, cos_theta). pdf = cos/pi."""
    r = math.sqrt(u)
    co, si = sincos_2pi(v)
    x = r * co
    y = r * si
    z = math.sqrt(max(0.0, 1.0 - u))
    t, b = onb(nx, ny, nz)
    return (x * t[0] + y * b[0] + z * nx, x * t[1] + y * b[1] + z * ny, x * t[2] + y * b[2] + z * nz, z)


@njit(cache=True, inline="always")
def triangle_point(u, v):
    """Uniform barycentrics (b1, b2) on a triangle from two uniforms: Heitz's low-distortion
    map ("A low-distortion map between triangle and square", 2019), no square root; the two
    cases are selects, not branches (u < v is a coin flip)."""
    lo = v > u
    b1 = 0.5 * u if lo else u - 0.5 * v
    b2 = v - 0.5 * u if lo else 0.5 * v
    return b1, b2


@njit(cache=True, inline="always")
def cone_direction(u, v, cos_max, ax, ay, az):
    """Uniform direction in the cone of half-angle acos(cos_max) around unit a. pdf = 1/solid angle."""
    c = 1.0 - u * (1.0 - cos_max)
    s = math.sqrt(max(0.0, 1.0 - c * c))
    co, si = sincos_2pi(v)
    t, b = onb(ax, ay, az)
    x = s * co
    y = s * si
    return (x * t[0] + y * b[0] + c * ax, x * t[1] + y * b[1] + c * ay, x * t[2] + y * b[2] + c * az)


@njit(cache=True, inline="always")
def power_heuristic(pa, pb):
    """MIS weight of the strategy with pdf pa against pb (Veach's power heuristic, beta = 2)."""
    a2 = pa * pa
    d = a2 + pb * pb
    return a2 / d if d > 0.0 else 0.0
