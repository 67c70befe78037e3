"""Neighbour tables (host side, scipy's cKDTree) and space-filling-curve ordering.

MFPM picks a fixed *count* of neighbours, not a smoothing length. On structured layouts the
k-th neighbour often ties with others at the same distance; breaking that tie one-sidedly gives
lopsided stencils, which a numpy prototype showed to stall the displacement error of the Kirsch
plate near 1.5e-3. :func:`neighbours` therefore returns *tie-complete* neighbourhoods: every
point within ``(1 + tie_rtol) * r_k``, padded to a static width with a mask.
"""

from __future__ import annotations

import os

import numpy as np
from scipy.spatial import cKDTree

from ._checks import check_no_duplicates, check_points

__all__ = ["knn", "neighbours", "morton_order", "DEFAULT_K"]

# Default neighbour counts (self included), chosen by measurement (benchmarks/README.md).
# Each completes point-symmetric shells on regular layouts (1D: 2 shells each side; 2D: the
# 3x3 block plus the 4 points at distance 2h; 3D: the whole 3x3x3 block). The smaller complete
# shells (9 in 2D, 19 in 3D) are exact on grids, but on clouds jittered by 0.2-0.3 h their
# first derivatives stopped converging in the max norm; 13 and 27 kept 2nd order.
DEFAULT_K = {1: 5, 2: 13, 3: 27}


def _check_k(k, n: int, func: str) -> int:
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
        raise ValueError(f"{func}: `k` must be an int, got {k!r}.")
    k = int(k)
    if k < 2:
        raise ValueError(f"{func}: `k` = {k}; it counts the particle itself, so use k >= 2.")
    if k > n:
        raise ValueError(f"{func}: `k` = {k} exceeds the number of points N = {n}; lower k.")
    return k


def knn(points, k: int) -> np.ndarray:
    """The k nearest neighbours of every particle, self first.

    Ties at the k-th distance are broken by cKDTree's order; prefer :func:`neighbours`, which
    keeps tied shells complete.

    Args:
        points: ``[N, dim]`` coordinates.
        k: neighbours per particle, the particle itself included (column 0).

    Returns:
        ``[N, k]`` int32 indices, sorted by distance, ``idx[:, 0] == arange(N)``.
    """
    p = check_points(points, "knn")
    k = _check_k(k, len(p), "knn")
    tree = cKDTree(p)
    check_no_duplicates(p, tree, "knn")
    _, idx = tree.query(p, k=k)
    idx = np.asarray(idx, dtype=np.int64).reshape(len(p), k)
    return _self_first(idx).astype(np.int32)


def _self_first(idx: np.ndarray, own: np.ndarray | None = None) -> np.ndarray:
    # cKDTree returns self first except when an exact tie at distance 0 exists (excluded by
    # the duplicate check); enforce it anyway so that column 0 is always the particle.
    own = np.arange(idx.shape[0]) if own is None else own
    if np.array_equal(idx[:, 0], own):
        return idx
    pos = np.argmax(idx == own[:, None], axis=1)
    idx = idx.copy()
    idx[np.arange(len(idx)), pos] = idx[:, 0]
    idx[:, 0] = own
    return idx


def neighbours(points, k, tie_rtol: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Tie-complete neighbourhoods: the k nearest plus every point tied with the k-th.

    Particle i keeps every point j with ``|x_j - x_i| <= (1 + tie_rtol) * r_k(i)``, where
    ``r_k(i)`` is its k-th smallest distance (self counts as the first). Rows are padded to
    the largest count K >= k with the particle's own index and ``mask=False``.

    Args:
        points: ``[N, dim]`` coordinates (host-only).
        k: the minimum neighbour count, self included: an int, or an ``[N]`` int array of
            per-particle counts (larger stencils near a boundary, say), all in one table.
        tie_rtol: relative distance tolerance that defines a tie.

    Returns:
        ``(index, mask)``: ``[N, K]`` int32 indices sorted by distance with self in column 0,
        and the ``[N, K]`` bool validity mask.
    """
    p = check_points(points, "neighbours")
    n = len(p)
    k_rows = _check_k_rows(k, n, "neighbours")
    if not (0.0 <= float(tie_rtol) < 0.5):
        raise ValueError(f"neighbours: `tie_rtol` = {tie_rtol}; use a value in [0, 0.5).")
    tree = cKDTree(p)
    check_no_duplicates(p, tree, "neighbours")
    return _tie_complete(tree, p, k_rows, tie_rtol)


def _check_k_rows(k, n: int, func: str) -> np.ndarray:
    if np.ndim(k) == 0:
        return np.full(n, _check_k(k, n, func), dtype=np.int64)
    ks = np.asarray(k)
    if ks.shape != (n,) or not np.issubdtype(ks.dtype, np.integer):
        raise ValueError(
            f"{func}: `k` must be an int or an [N] = [{n}] int array, got shape {ks.shape} "
            f"and dtype {ks.dtype}."
        )
    for value in (int(ks.min()), int(ks.max())):
        _check_k(value, n, func)
    return ks.astype(np.int64)


def _tie_complete(tree, p, k_rows, tie_rtol, rows=None):
    """Tie-complete neighbourhoods of ``p[rows]`` (all if None) with per-row counts."""
    dist, idx = _query(tree, p if rows is None else p[rows], k_rows, tie_rtol)
    return _cut(dist, idx, k_rows, tie_rtol, rows)


def _workers() -> int:
    """The cores this process may use now, for the KD-tree query (not os.cpu_count(), which
    counts cores a container or an affinity mask withholds; -1: all, where unknown)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else -1


def _query(tree, q, k_rows, tie_rtol):
    """Sorted distances and indices, wide enough to hold every row's tied shell."""
    n, m = tree.n, len(q)
    k_max = int(np.max(k_rows))
    # Room for a tied shell beyond the k-th (a grid's shells hold 4-24 points), doubled below
    # while some row's shell fills it: the query's cost grows with its width.
    extra = max(8, k_max // 4)
    while True:
        kq = min(n, k_max + extra)
        dist, idx = tree.query(q, k=kq, workers=_workers())
        dist = dist.reshape(m, kq)
        idx = np.asarray(idx, dtype=np.int64).reshape(m, kq)
        counts = _keep(dist, k_rows, tie_rtol).sum(axis=1)
        if kq == n or counts.max() < kq:
            return dist, idx
        extra *= 2


def _keep(dist, k_rows, tie_rtol):
    # The absolute floor keeps exact ties on a grid tied after round-off.
    # Infinite distances pad a query (interior-only boundary stencils) and are never kept, and
    # a row asking for more candidates than the query holds keeps all of them.
    r_k = dist[np.arange(len(dist)), np.minimum(np.asarray(k_rows), dist.shape[1]) - 1]
    cut = r_k * (1.0 + tie_rtol) + 1e-12 * dist[:, 1]
    return (dist <= cut[:, None]) & np.isfinite(dist)


def _cut(dist, idx, k_rows, tie_rtol, rows=None):
    """The padded, masked table of the first k_rows (tie-complete) of a sorted query."""
    keep = _keep(dist, k_rows, tie_rtol)
    width = int(keep.sum(axis=1).max())
    own = np.arange(len(idx)) if rows is None else np.asarray(rows)
    idx, keep = _self_first(idx[:, :width], own), keep[:, :width]
    idx = np.where(keep, idx, own[:, None])
    return idx.astype(np.int32), keep


def morton_order(points, bits: int | None = None) -> np.ndarray:
    """A permutation that sorts particles along a Morton (Z-order) curve.

    Neighbour gathers over particles in curve order touch nearby memory, which makes the
    KD-tree query and the gather matvec markedly faster on large clouds. Use it as
    ``perm = morton_order(p); p_sorted = p[perm]``; ``np.argsort(perm)`` maps back.

    Args:
        points: ``[N, dim]`` coordinates.
        bits: bits per axis (default: 21 in 3D, 31 in 2D, 62 in 1D).

    Returns:
        ``[N]`` int64 permutation.
    """
    p = check_points(points, "morton_order")
    n, dim = p.shape
    bits = bits or {1: 62, 2: 31, 3: 21}[dim]
    lo, hi = p.min(axis=0), p.max(axis=0)
    scale = np.where(hi > lo, hi - lo, 1.0)
    q = ((p - lo) / scale * ((1 << bits) - 1)).astype(np.uint64)
    code = np.zeros(n, dtype=np.uint64)
    for b in range(bits):
        for a in range(dim):
            bit = (q[:, a] >> np.uint64(b)) & np.uint64(1)
            code |= bit << np.uint64(b * dim + a)
    return np.argsort(code, kind="stable")
