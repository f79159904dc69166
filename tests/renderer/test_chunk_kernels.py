"""renderer.chunk_kernels.chunk_pieces against the rule it implements, written out in Python with
numpy's float floor division: the same pieces and chunks, whatever shortcuts the kernel takes."""
from __future__ import annotations

import numpy as np
import pytest

from renderer.chunk_kernels import chunk_pieces


def reference(sample_count, breadth, chunk_rays):
    """Pieces of floor(chunk_rays / max(breadth, 1)) samples (at least 1) per pixel; a chunk
    starts at the first piece and wherever floor(running cost before the piece / chunk_rays)
    changes (cost = samples x max(breadth, 1))."""
    slot, first, count, start = [], [], [], []
    running, prev = 0.0, None
    for i, (s, b) in enumerate(zip(sample_count, breadth)):
        cost = b if b > 1.0 else 1.0
        pp = max(int(np.floor_divide(float(chunk_rays), cost)), 1)
        for f in range(0, int(s), pp):
            c = min(pp, int(s) - f)
            running += c * cost
            chunk = int(np.floor_divide(running - c * cost, float(chunk_rays)))
            if prev is None or chunk != prev:
                start.append(len(slot))
            prev = chunk
            slot.append(i), first.append(f), count.append(c)
    start.append(len(slot))
    return np.array(slot), np.array(first), np.array(count), np.array(start)


@pytest.mark.parametrize("seed", range(6))
def test_chunk_pieces_follow_the_rule(seed):
    rng = np.random.default_rng(seed)
    for _ in range(40):
        n = int(rng.integers(0, 60))
        chunk_rays = int(rng.choice([1, 3, 7, 300, 65536]))
        sample_count = rng.integers(0, 40 if chunk_rays < 300 else 5000, n).astype(np.int64)
        kind = int(rng.integers(0, 3))
        breadth = (rng.uniform(0.0, 40.0, n) if kind == 0 else np.ones(n) if kind == 1
                   else np.repeat(rng.choice([0.5, 1.0, 7.0 / 3.0, 4.0, 1e6], n // 4 + 1), 4)[:n])
        got = chunk_pieces(sample_count, np.ascontiguousarray(breadth), chunk_rays)
        for a, b in zip(got, reference(sample_count, breadth, chunk_rays)):
            assert np.array_equal(a, b)
