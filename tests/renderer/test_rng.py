"""Counter-based random numbers: pairs from one hash are uniform and independent of each other
and of the key's other dimensions (chi-square bounds over many keys)."""
from __future__ import annotations

import numpy as np
import pytest
from numba import njit, uint64

from renderer.rng import DIM_LIGHT_PICK, DIM_LIGHT_UV, DIM_SPLIT, child_key, key_pair, sample_key, uniform, uniform_pair


@njit(cache=False)
def _draws(n, j):
    """Per j-th child of n camera samples: its own pair, both NEE pairs and the split number."""
    out = np.empty((n, 7))
    for i in range(n):
        kc = child_key(sample_key(7, 0, i % 97, i // 97), j)
        out[i, 0], out[i, 1] = key_pair(kc)
        out[i, 2], out[i, 3] = uniform_pair(kc, DIM_LIGHT_PICK)
        out[i, 4], out[i, 5] = uniform_pair(kc, DIM_LIGHT_UV)
        out[i, 6] = uniform(kc, DIM_SPLIT)
    return out


def _chi2_per_dof(a, b, bins=16):
    h, _, _ = np.histogram2d(a, b, bins=bins, range=[[0, 1], [0, 1]])
    e = a.shape[0] / bins ** 2
    return ((h - e) ** 2 / e).sum() / (bins ** 2 - 1)


def test_pairs_are_uniform_and_independent():
    d = _draws(1 << 18, 0)
    assert d.min() >= 0.0 and d.max() < 1.0
    # every pair of the seven numbers, within a pair and across dimensions: a 16x16 histogram is
    # flat (chi^2 / dof of 255 dof has sd 0.09; 1.4 is > 4 sd)
    for i in range(7):
        for j in range(i + 1, 7):
            assert _chi2_per_dof(d[:, i], d[:, j]) < 1.4, (i, j)
    # and siblings (children 0 and 1 of the same ray) do not share numbers
    e = _draws(1 << 18, 1)
    for i in range(7):
        assert _chi2_per_dof(d[:, i], e[:, i]) < 1.4, i
        assert _chi2_per_dof(d[:, 0], e[:, i]) < 1.4, i


def test_pair_halves_have_32_bit_steps():
    """2^-32 resolution: the halves of a value are its high and low words."""
    hi, lo = njit(lambda k: key_pair(uint64(k)))(0x00000003_00000005)
    assert hi == 3 / 2 ** 32 and lo == 5 / 2 ** 32


def test_fixed_uniforms_are_numpys_sequence_shared_read_only_for_small_images():
    from renderer.rng import _FIXED_CACHE_PIXELS, fixed_uniforms

    small = fixed_uniforms(0x2F1257, 4096)
    assert np.array_equal(small, np.random.default_rng(0x2F1257).random(4096))
    assert fixed_uniforms(0x2F1257, 4096) is small and not small.flags.writeable
    with pytest.raises(ValueError):
        small[0] = 0.5  # a caller cannot change what the next job rounds with
    assert not np.array_equal(fixed_uniforms(0x70BB0E, 4096), small)
    big = fixed_uniforms(7, _FIXED_CACHE_PIXELS + 1)
    assert fixed_uniforms(7, _FIXED_CACHE_PIXELS + 1) is not big
    assert np.array_equal(big[:10], np.random.default_rng(7).random(10))
