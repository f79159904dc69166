"""The final stage's cut (renderer.cut_kernels) against the numpy passes it replaced."""
from __future__ import annotations

import numpy as np
import pytest

from renderer.cut_kernels import cut_pieces


def numpy_pieces(N, cost, size):
    """renderer.job.cut_tasks' pieces as it computed them in numpy (session 16)."""
    per_piece = np.maximum(1, np.floor(size / cost)).astype(np.int64)
    pieces = -(-N // per_piece)
    piece_px = np.repeat(np.arange(N.shape[0]), pieces)
    head = np.repeat(np.cumsum(pieces) - pieces, pieces)
    start = (np.arange(piece_px.shape[0]) - head) * per_piece[piece_px]
    count = np.minimum(per_piece[piece_px], N[piece_px] - start)
    piece_cost = count * cost[piece_px]
    task_of = ((np.cumsum(piece_cost) - piece_cost) // size).astype(np.int64)
    return piece_px, start, count, task_of


@pytest.mark.parametrize("seed", range(6))
def test_the_kernel_cuts_the_same_pieces_and_tasks_as_numpy(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 3000))
    N = rng.integers(0, [3, 40, 5000][seed % 3], n).astype(np.int64)  # zeros, small and huge pixels
    N[rng.random(n) < 0.2] = 0
    cost = np.maximum(rng.lognormal(1.5, 1.0, n), 1.0)
    total = float(np.sum(N * cost))
    for size in (1.0, 37.5, max(total / 32, 1.0), max(total, 1.0)):
        got = cut_pieces(N, cost, float(size))
        want = numpy_pieces(N, cost, size)
        for g, w, name in zip(got, want, ("pixel", "start", "count", "task")):
            assert g.dtype == np.int64 and np.array_equal(g, w), (name, size)
    assert all(a.size == 0 for a in cut_pieces(np.zeros(4, np.int64), np.ones(4), 10.0))
