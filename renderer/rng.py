"""Counter-based random numbers: every random number is a pure function of its coordinates.

A camera sample's key is hash(seed, stream, pixel, sample index); a spawned ray's key is
hash(parent key, child index); a random number is hash(key, dimension). So a ray's randomness
depends only on (job seed, stream, pixel, sample index, the child indices along its path, level
implicitly through the path, dimension) and a tile renders the same bytes whichever process
renders it and however the image is cut. The mixer is SplitMix64's finaliser (Steele et al. 2014),
which passes BigCrush when fed a counter.
"""
from __future__ import annotations

import numpy as np
from numba import njit, uint64

_GOLDEN = uint64(0x9E3779B97F4A7C15)
_M1 = uint64(0xBF58476D1CE4E5B9)
_M2 = uint64(0x94D049BB133111EB)
_INV53 = 1.0 / 9007199254740992.0  # 2^-53: maps the top 53 bits to [0, 1)

# Random dimensions. Each use of randomness at a ray has its own, so no two draws correlate.
DIM_JITTER_X = 0
DIM_JITTER_Y = 1
DIM_SPLIT = 2  # stochastic rounding of the rate at the intersection this ray makes
DIM_DIR_U = 3  # the ray's own direction (cosine-weighted), chosen by its parent
DIM_DIR_V = 4
DIM_LIGHT_PICK = 5  # NEE: which light (area emitters or the sun)
DIM_LIGHT_TRI = 6  # NEE: which emitting triangle
DIM_LIGHT_U = 7  # NEE: point on the triangle / direction in the sun's cone
DIM_LIGHT_V = 8


@njit(cache=True, inline="always")
def mix64(z):
    z = uint64(z)
    z = (z ^ (z >> uint64(30))) * _M1
    z = (z ^ (z >> uint64(27))) * _M2
    return z ^ (z >> uint64(31))


_CHILD_DOMAIN = uint64(1 << 40)  # child indices hash apart from random dimensions (both small ints)


@njit(cache=True, inline="always")
def combine(key, value):
    """Key of a child coordinate: hash(key, value)."""
    return mix64(uint64(key) ^ mix64(uint64(value) * _GOLDEN + _GOLDEN))


@njit(cache=True, inline="always")
def child_key(key, j):
    """Key of the j-th ray spawned at the intersection a ray with `key` makes; never equal to
    the value behind uniform(key, dim), so a child's randomness is not its parent's."""
    return combine(key, _CHILD_DOMAIN + uint64(j))


@njit(cache=True)
def sample_key(seed, stream, pixel, sample):
    """Root key of camera sample `sample` of flat pixel `pixel`."""
    k = combine(uint64(seed), uint64(stream))
    k = combine(k, uint64(pixel))
    return combine(k, uint64(sample))


@njit(cache=True, inline="always")
def uniform(key, dim):
    """A float64 in [0, 1), a pure function of (key, dim)."""
    return float(combine(key, uint64(dim)) >> uint64(11)) * _INV53


@njit(cache=True)
def sample_keys(seed, stream, pixels, samples):
    """Vectorised sample_key: pixels, samples (n,) int64 -> keys (n,) uint64."""
    out = np.empty(pixels.shape[0], np.uint64)
    for i in range(pixels.shape[0]):
        out[i] = sample_key(seed, stream, pixels[i], samples[i])
    return out
