"""Per-particle stencils for the higher Taylor orders (host side, numpy and scipy's cKDTree).

At order 3 and 4 the moment system holds every monomial up to that degree (2D: 9 and 14 terms,
3D: 19 and 34), so a stencil needs more neighbours than at order 2, and one-sided stencils on and
next to a boundary need more still: a single k either leaves some of them singular or pads every
row to the boundary's size. So each particle gets its own count, in one padded, masked and
tie-complete table:

- ``k`` inside, and ``k_boundary`` on a boundary particle or on one whose interior stencil reaches
  a boundary particle (:data:`STENCIL_K` holds the defaults per dimension and order);
- a stencil whose Jacobi-scaled moment matrix has a condition number above :data:`COND_MAX` is
  grown by :data:`GROW_STEP` neighbours at a time, up to :data:`GROW_STEPS` times; one still
  ill-conditioned then raises ``ValueError`` naming the particles and the condition number.

Order 2 keeps one k for every particle and no growth, so its operators are the paper's.

With ``interior_only``, a boundary particle's stencil is itself plus its nearest *interior*
particles. Its rows then couple no other boundary particle, so the boundary block K_BB of the
condensed dynamics is particle-local (a ``dim x dim`` block per particle, inverted on the
device) instead of a sparse system along the whole boundary that needs a host solve per step.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from ._checks import check_no_duplicates, check_points, head
from ._neighbours import DEFAULT_K, _check_k, _cut, _query
from ._operators import _alpha, min_neighbours, unknowns

__all__ = [
    "STENCIL_K",
    "COND_MAX",
    "Stencils",
    "default_k",
    "stencil_table",
    "grow",
    "BOUNDARY_STENCILS",
]

BOUNDARY_STENCILS = ("all", "interior")  # what a boundary particle's stencil is drawn from

# (dim, order) -> (k inside, k on and next to the boundary), self included, chosen by
# measurement (benchmarks/README.md, "High-order operators"). Order 2 is DEFAULT_K everywhere.
STENCIL_K = {
    (1, 2): (DEFAULT_K[1], DEFAULT_K[1]),
    (1, 3): (5, 7),
    (1, 4): (7, 9),
    (2, 2): (DEFAULT_K[2], DEFAULT_K[2]),
    (2, 3): (21, 30),
    (2, 4): (30, 37),
    (3, 2): (DEFAULT_K[3], DEFAULT_K[3]),
    (3, 3): (60, 80),
    (3, 4): (90, 110),
}

# Condition number of the Jacobi-scaled moment matrix above which a stencil is grown. The
# weights lose about log10(cond) digits, so 1e8 still leaves 8 in float64.
COND_MAX = 1e8
GROW_STEP = {1: 2, 2: 8, 3: 16}
GROW_STEPS = 6


@dataclasses.dataclass(frozen=True)
class Stencils:
    """A per-particle stencil table.

    Attributes:
        neighbours: ``[N, K]`` int32, self first, sorted by distance, padding last.
        mask: ``[N, K]`` bool.
        k_rows: ``[N]`` int64 requested count per particle (the table keeps ties beyond it).
        grown: indices of the particles whose stencils were grown for conditioning.
    """

    neighbours: np.ndarray
    mask: np.ndarray
    k_rows: np.ndarray
    grown: np.ndarray


def default_k(dim: int, order: int) -> tuple[int, int]:
    """``(k inside, k near the boundary)`` for a dimension and Taylor order."""
    return STENCIL_K[dim, order]


def stencil_table(
    points, boundary, k: int, k_boundary: int, tie_rtol: float, func: str, interior_only=False
):
    """Tie-complete table with ``k`` inside and ``k_boundary`` on and next to the boundary.

    Args:
        points: ``[N, dim]``.
        boundary: ``[N]`` bool, True on boundary particles.
        k, k_boundary: counts, self included.
        tie_rtol: as in :func:`mfpm_jax.neighbours`.
        func: caller's name for messages.
        interior_only: draw the boundary particles' neighbours from the interior particles.

    Returns:
        ``(query, Stencils)``; ``query(rows, k_rows)`` (sorted distances and global indices
        of each row's candidates, self first) serves :func:`grow`.
    """
    p = check_points(points, func)
    n = len(p)
    k, k_boundary = _check_k(k, n, func), _check_k(k_boundary, n, func)
    tree = cKDTree(p)
    check_no_duplicates(p, tree, func)
    query = _query_all(tree, p, tie_rtol)
    if interior_only:
        query = _query_interior(query, p, boundary, max(k, k_boundary), tie_rtol, func)
    k_rows = np.full(n, k, dtype=np.int64)
    rows = np.arange(n)
    dist, idx = query(rows, np.full(n, max(k, k_boundary)))
    if k_boundary != k:
        # One query serves both cuts: the interior stencil decides who is next to a boundary.
        inner, keep = _cut(dist, idx, k_rows, tie_rtol)
        near = boundary | np.any(boundary[inner] & keep, axis=1)
        k_rows[near] = k_boundary
    nbr, mask = _cut(dist, idx, k_rows, tie_rtol)
    return query, Stencils(nbr, mask, k_rows, np.zeros(0, dtype=np.int64))


def _query_all(tree, p, tie_rtol):
    return lambda rows, k_rows: _query(tree, p[rows], k_rows, tie_rtol)


def _query_interior(query_all, p, boundary, k_max, tie_rtol, func):
    """``query_all`` for interior rows; boundary rows get themselves (distance 0) plus their
    nearest interior particles, padded with infinite distances to one width."""
    inner = np.flatnonzero(~boundary)
    if len(inner) + 1 < k_max:
        raise ValueError(
            f"{func}: boundary_stencils='interior' needs at least {k_max - 1} interior particles "
            f"for the boundary stencils of {k_max} neighbours, but the cloud has {len(inner)}; "
            f"use boundary_stencils='all' or a finer cloud."
        )
    tree_in = cKDTree(p[inner])

    def query(rows, k_rows):
        rows, k_rows = np.asarray(rows), np.asarray(k_rows)
        on_b = boundary[rows]
        if not on_b.any():
            return query_all(rows, k_rows)
        parts = [(~on_b, query_all(rows[~on_b], k_rows[~on_b]))] if (~on_b).any() else []
        rb = rows[on_b]
        d, i = _query(tree_in, p[rb], np.minimum(k_rows[on_b] - 1, len(inner)), tie_rtol)
        parts.append(
            (on_b, (np.hstack([np.zeros((len(rb), 1)), d]), np.hstack([rb[:, None], inner[i]])))
        )
        width = max(d.shape[1] for _, (d, _) in parts)
        dist = np.full((len(rows), width), np.inf)
        idx = np.repeat(rows[:, None], width, axis=1)
        for sel, (d, i) in parts:
            dist[sel, : d.shape[1]], idx[sel, : i.shape[1]] = d, i
        return dist, idx

    return query


def moment_conditions(points, nbr, mask, proj, *, variant: str, order: int, kernel: bool):
    """Exact 2-norm condition numbers of the Jacobi-scaled moment matrices (numpy).

    Built as the JAX kernel builds them (offsets over the mean neighbour distance, projection
    weights normalised per row, times ``exp(-(|d|/h)^2)`` if ``kernel``).

    Args:
        points: ``[N, dim]`` all particles.
        nbr, mask: ``[R, K]`` stencils of the rows to check.
        proj: ``[R, K]`` projection weights (volumes), 0 on padding and, for MFPM, on self.
        variant, order, kernel: as the operators.

    Returns:
        ``[R]`` condition numbers (inf for singular matrices).
    """
    dim = points.shape[1]
    rows = nbr[:, 0]
    d = points[nbr] - points[rows][:, None, :]
    r = np.linalg.norm(d, axis=-1)
    valid = proj > 0
    live = valid & (r > 0)
    h = np.where(live, r, 0.0).sum(1) / np.maximum(live.sum(1), 1)
    w = proj / proj.max(axis=1, keepdims=True)
    if kernel:
        w = w * np.exp(-((r / h[:, None]) ** 2))
    ds = d / h[:, None, None]
    alphas = [_alpha(u, dim) for u in unknowns(dim, variant, order)]
    W = np.stack([np.prod([ds[..., c] ** a[c] for c in range(dim)], axis=0) for a in alphas], -1)
    M = np.matmul(np.swapaxes(W * w[..., None], 1, 2), W)
    dg = np.sqrt(np.einsum("raa->ra", M))
    with np.errstate(divide="ignore", invalid="ignore"):
        S = M / dg[:, :, None] / dg[:, None, :]
        ev = np.linalg.eigvalsh(np.nan_to_num(S))
        cond = ev[:, -1] / ev[:, 0]
    return np.where(np.isfinite(cond) & (ev[:, 0] > 0), cond, np.inf)


def grow(
    query, points, st: Stencils, rows, proj_of, *, variant, order, kernel, tie_rtol, func: str
) -> Stencils:
    """Grow the ill-conditioned stencils among ``rows`` until they pass :data:`COND_MAX`.

    Args:
        query: the candidate query of :func:`stencil_table`.
        points: ``[N, dim]``.
        st: the current table.
        rows: particle indices to check.
        proj_of: ``f(nbr, mask) -> [R, K]`` projection weights for stencil rows.
        variant, order, kernel, tie_rtol: as the operators and the table.
        func: caller's name for messages.

    Returns:
        The table with grown stencils (``st`` itself if none needed it).

    Raises:
        ValueError: a stencil still exceeds :data:`COND_MAX` after :data:`GROW_STEPS` steps.
    """
    p = np.asarray(points, dtype=np.float64)
    dim = p.shape[1]
    rows = np.asarray(rows, dtype=np.int64)
    nbr, mask = st.neighbours[rows], st.mask[rows]
    cond = moment_conditions(
        p, nbr, mask, proj_of(nbr, mask), variant=variant, order=order, kernel=kernel
    )
    bad = rows[cond > COND_MAX]
    if not bad.size:
        return st
    k_rows = st.k_rows.copy()
    new = {}
    for _ in range(GROW_STEPS):
        k_rows[bad] = np.minimum(k_rows[bad] + GROW_STEP[dim], len(p))
        dist, idx = query(bad, k_rows[bad])
        nb, mk = _cut(dist, idx, k_rows[bad], tie_rtol, bad)
        cond = moment_conditions(
            p, nb, mk, proj_of(nb, mk), variant=variant, order=order, kernel=kernel
        )
        ok = cond <= COND_MAX
        for j in np.flatnonzero(ok):
            new[int(bad[j])] = (nb[j], mk[j])
        bad, worst = bad[~ok], cond[~ok]
        if not bad.size:
            break
    else:
        i = int(np.argmax(worst))
        raise ValueError(
            f"{func}: the order-{order} moment matrix of particle(s) {head(bad)} stays "
            f"ill-conditioned (condition number {worst[i]:.2e} at particle {int(bad[i])}, above "
            f"{COND_MAX:.0e}) after growing its stencil to {int(k_rows[bad[i]])} neighbours; "
            f"the neighbours are badly spread for a degree-{order} fit. Use a lower `order`, "
            f"or spread the particles more evenly there."
        )
    width = max(st.neighbours.shape[1], max(len(v[0]) for v in new.values()))
    n = len(p)
    nbr = np.full((n, width), -1, dtype=np.int32)
    nbr[:] = np.arange(n, dtype=np.int32)[:, None]
    nbr[:, : st.neighbours.shape[1]] = st.neighbours
    mask = np.zeros((n, width), dtype=bool)
    mask[:, : st.mask.shape[1]] = st.mask
    for i, (nb, mk) in new.items():
        nbr[i] = i
        mask[i] = False
        nbr[i, : len(nb)], mask[i, : len(mk)] = nb, mk
    grown = np.array(sorted(new), dtype=np.int64)
    return Stencils(nbr, mask, k_rows, np.union1d(st.grown, grown))


def check_counts(st: Stencils, dim: int, variant: str, order: int, func: str) -> None:
    """Raise if any stencil has fewer neighbours than the moment system has unknowns."""
    need = min_neighbours(dim, variant, order)
    counts = st.mask.sum(axis=1)
    few = np.flatnonzero(counts < need)
    if few.size:
        raise ValueError(
            f"{func}: particle(s) {head(few)} have {int(counts.min())} neighbour(s) (self "
            f"included) but the {dim}D order-{order} moment matrix needs {need}; use k >= {need}."
        )
