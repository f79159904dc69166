"""Strata of a split: K equal-area cells of the unit square, one per child.

Where the first intersection spawns K >= 2 children (final tasks), their directions' uniform
pairs go one into each of K cells instead of independently (renderer.shade_kernels). Each child
is still uniform over its cell and the cells have area 1/K, so the sum of the K children keeps
its expectation (K times a child's) and loses the between-cell variance (method.md (d3) with
stratified children; renderer.variance.strata_reduction). Their light samples stay independent:
their cells matched to the directions' by a random permutation cost 7% of the Cornell box's
final stage for no measured gain (README).

The cells: rows = isqrt(K) strips in v; row i holds cols_i = K // rows cells (the first K % rows
rows one more), its height cols_i / K, so that every cell is 1/K of the square and nearly square.
Cells are numbered row-major from v = 0. For K = 1 the one cell is the square, mapped exactly
(u, v) -> (u, v), so a render without splitting is unchanged bit for bit.

`cell_of` is the inverse map (which cell a point lies in): the pilot, whose children are
independent, uses it to estimate the between-cell variance of every K from its sibling pairs
(renderer.tree_kernels.strata_pairs).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

# Largest K whose between-cell variance the pilot estimates. A split of more children is
# credited with this K's (finer cells remove at least as much: conservative); the rates of the
# example scenes are 2-4 in most pixels (docs/report.md, cost of the method), and each K costs
# the pilot a pass over its sibling pairs and the scheduling stage a pooled ratio
K_MODEL = 4


@njit(cache=True, inline="always")
def shape(K):
    """(rows, q, rem) of K >= 1 cells: rows strips, q = K // rows cells a strip, the first rem
    strips one more."""
    rows = int(math.sqrt(K))  # exact for K < 2^52: a square's root is exact in float64
    if (rows + 1) * (rows + 1) <= K:
        rows += 1
    return rows, K // rows, K % rows


@njit(cache=True, inline="always")
def to_cell(K, j, u, v):
    """(u, v) in [0, 1)^2 mapped into cell j of K (0 <= j < K), measure-preserving."""
    if K <= 1:
        return u, v
    rows, q, rem = shape(K)
    return to_cell_of(K, q, rem, j, u, v)


@njit(cache=True, inline="always")
def to_cell_of(K, q, rem, j, u, v):
    """to_cell for K >= 2 with its shape's q, rem given (a split maps all its children)."""
    big = rem * (q + 1)  # cells in the strips of q + 1
    if j < big:
        cols = q + 1
        i = j // cols
        first = i * cols
    else:
        cols = q
        i = rem + (j - big) // q
        first = big + (i - rem) * q
    c = j - first
    return (c + u) / cols, (first + v * cols) / K


@njit(cache=True, inline="always")
def cell_of(K, u, v):
    """The cell of K that (u, v) in [0, 1)^2 lies in (the inverse of to_cell)."""
    if K <= 1:
        return 0
    rows, q, rem = shape(K)
    return cell_of_shaped(K, rows, q, rem, u, v)


@njit(cache=True, inline="always")
def cell_of_shaped(K, rows, q, rem, u, v):
    """cell_of for K >= 2 with its shape given (the pilot's pairs test every K on each pair)."""
    big = rem * (q + 1)
    t = v * K  # cells of the strips below v, fractionally
    if t < big:
        cols = q + 1
        i = min(int(t / cols), rem - 1)
        first = i * cols
    else:
        cols = q
        i = min(rem + int((t - big) / q), rows - 1)
        first = big + (i - rem) * q
    return first + min(int(u * cols), cols - 1)


@njit(cache=True)
def cells_of(K, u, v):
    """cell_of over arrays u, v (n,) -> (n,) int64 (tests and studies)."""
    out = np.empty(u.shape[0], np.int64)
    for k in range(u.shape[0]):
        out[k] = cell_of(K, u[k], v[k])
    return out


@njit(cache=True)
def to_cells(K, j, u, v):
    """to_cell over arrays j, u, v (n,) -> (u', v') (n,) each (tests and studies)."""
    a = np.empty(u.shape[0])
    b = np.empty(u.shape[0])
    for k in range(u.shape[0]):
        a[k], b[k] = to_cell(K, j[k], u[k], v[k])
    return a, b
