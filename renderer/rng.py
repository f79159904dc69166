"""Counter-based random numbers: every random number is a pure function of its coordinates.

A camera sample's key is hash(seed, stream, pixel, sample index); a spawned ray's key is
hash(parent key, child index); a random number is hash(key, dimension). So a ray's randomness
depends only on (job seed, stream, pixel, sample index, the child indices along its path, level
implicitly through the path, dimension) and a tile renders the same bytes whichever process
renders it and however the image is cut. The mixer is SplitMix64's finaliser (Steele et al. 2014),
which passes BigCrush when fed a counter.

Hashes are much of the per-ray cost, so numbers come in pairs where 2^-32 resolution is plenty
(`halves`: the two 32-bit halves of one 64-bit hash): a pair dimension gives two numbers, and a
ray's key, itself a hash output, gives the ray's own pair, DIM_SELF (a camera ray's jitter in its
pixel, a spawned ray's direction) at no extra hash. Every other number of the ray hashes the key
with a distinct dimension, so no two draws share bits.
"""
from __future__ import annotations

import numpy as np
from numba import njit, uint64

_GOLDEN = uint64(0x9E3779B97F4A7C15)
_M1 = uint64(0xBF58476D1CE4E5B9)
_M2 = uint64(0x94D049BB133111EB)
_INV53 = 1.0 / 9007199254740992.0  # 2^-53: maps the top 53 bits to [0, 1)
_INV32 = 1.0 / 4294967296.0  # 2^-32: maps a 32-bit half to [0, 1)
_LOW32 = uint64(0xFFFFFFFF)

# Random dimensions. Each use of randomness at a ray has its own, so no two draws correlate.
# DIM_SELF is the key's own halves (`key_pair`), no hash: a camera ray's jitter in its pixel (x, y),
# a spawned ray's direction (cosine-weighted), chosen by its parent.
DIM_SPLIT = 0  # stochastic rounding of the rate at the intersection this ray makes
DIM_LIGHT_PICK = 1  # pair: NEE's light (area emitters or the sun), its emitting triangle
DIM_LIGHT_UV = 2  # pair: NEE's point on the triangle / direction in the sun's cone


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


@njit(cache=True, inline="always")
def halves(h):
    """(high, low) 32-bit halves of a 64-bit hash value h as two floats in [0, 1), step 2^-32.

    A SplitMix64 output's halves are as independent as any two of its outputs (the finaliser
    avalanches every input bit into both), and 2^-32 is far finer than the float32 rays the
    numbers end up in."""
    return float(h >> uint64(32)) * _INV32, float(h & _LOW32) * _INV32


@njit(cache=True, inline="always")
def uniform_pair(key, dim):
    """Two floats in [0, 1), a pure function of (key, dim): the halves of hash(key, dim). A pair
    dimension names both numbers."""
    return halves(combine(key, uint64(dim)))


@njit(cache=True, inline="always")
def key_pair(key):
    """The ray's own pair (DIM_SELF): the halves of its key, which is a hash output."""
    return halves(uint64(key))


# Fixed uniform sequences (the verification round's stochastic rounding, renderer.verify and
# renderer.reallocate) are constants of (seed, length), made anew 2-3 times a job: ~0.1 ms each
# at 128^2, ~70 ms at 2048^2. Kept for images up to this many pixels (8 MiB a sequence), where
# they are a measurable share of a small job; a large one's are a small share of its work.
_FIXED_CACHE_PIXELS = 1 << 20
_fixed: dict[tuple[int, int], np.ndarray] = {}


def fixed_uniforms(seed: int, n: int) -> np.ndarray:
    """np.random.default_rng(seed).random(n), (n,) float64 in [0, 1), the same numbers in every
    process; read-only (shared between calls for n <= _FIXED_CACHE_PIXELS)."""
    key = (int(seed), int(n))
    got = _fixed.get(key)
    if got is None:
        got = np.random.default_rng(seed).random(n)
        got.flags.writeable = False
        if n <= _FIXED_CACHE_PIXELS:
            if len(_fixed) >= 8:  # a few image sizes' worth; a process rarely sees more
                _fixed.clear()
            _fixed[key] = got
    return got
