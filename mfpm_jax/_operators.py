"""MFPM derivative operators: batched moment-matrix solves turned into stencil weights.

For particle i with neighbours j and offsets d_j = x_j - x_i (paper eqs. 4-7):

    A_i[k, m] = sum_j W_k(d_j) P_m(d_j) w_ij,     f_i[k] = sum_j W_k(d_j) (u_j - u_i) w_ij,
    D_i = A_i^{-1} f_i,
    D_{r,ij} = sum_k (A_i^{-1})_{rk} (W_k(d_j) w_ij - delta_ij sum_h W_k(d_h) w_ih),

with Taylor monomials P_m(d) = d^alpha / alpha! and projection functions W_k(d) = d^alpha.
Because P = C W with C = diag(1/alpha!), A_i = M_i C where M_i = sum_j w_ij W W^T is
symmetric positive definite whenever A_i is non-singular. So the kernel solves M_i by an
unrolled Cholesky factorisation written on arrays of all particles at once ("structure of
arrays"): each of the m(m+1)/2 entries is an [N] array and every step is elementwise, which XLA
fuses into a few passes over memory instead of N tiny LAPACK calls.

Offsets are scaled by a local length h_i (the mean neighbour distance) before the moments are
formed, and the weights are scaled back by h_i^|alpha|; otherwise cond(A_i) grows like 1/h^2.

The MSPH variant keeps u_i as an unknown too (W_0 = P_0 = 1, matrices of size m + 1); its
"value" operator is then a smoothed interpolant, and no row-sum correction is applied.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import check_points, head, host_array, is_traced

__all__ = ["Operators", "operators", "derivative_names", "condition_numbers"]

# Multi-indices in the paper's order (eq. 5 and its 2D reduction k = 1, 2, 4, 5, 7).
_ALPHAS = {
    1: {"x": (1,), "xx": (2,)},
    2: {"x": (1, 0), "y": (0, 1), "xx": (2, 0), "yy": (0, 2), "xy": (1, 1)},
    3: {
        "x": (1, 0, 0), "y": (0, 1, 0), "z": (0, 0, 1),
        "xx": (2, 0, 0), "yy": (0, 2, 0), "zz": (0, 0, 2),
        "xy": (1, 1, 0), "yz": (0, 1, 1), "xz": (1, 0, 1),
    },
}  # fmt: skip

# Below this pivot ratio (pivot / diagonal, <= 1/cond) a moment matrix counts as singular.
SINGULAR_PIVOT = 1e-10


def derivative_names(dim: int, variant: str = "mfpm") -> tuple[str, ...]:
    """The unknowns of the moment system: ``("x", "xx")`` in 1D, five in 2D, nine in 3D.

    The MSPH variant prepends ``"value"``.
    """
    names = tuple(_ALPHAS[dim])
    return ("value",) + names if variant == "msph" else names


def _alpha(name: str, dim: int) -> tuple[int, ...]:
    return (0,) * dim if name == "value" else _ALPHAS[dim][name]


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["neighbours", "mask", "weights", "h", "pivot"],
    meta_fields=["dim", "variant"],
)
@dataclasses.dataclass(frozen=True)
class Operators:
    """Derivative stencils on a fixed neighbour table.

    Attributes:
        neighbours: ``[N, K]`` int32 neighbour indices, self in column 0.
        mask: ``[N, K]`` bool, False on padding.
        weights: dict from derivative name (``"x"``, ``"xy"``, ...) to ``[N, K]`` weights, so
            that ``(D_r u)_i = sum_k weights[r][i, k] * u[neighbours[i, k]]``.
        h: ``[N]`` local lengths used to scale the moment matrices.
        pivot: ``[N]`` smallest Cholesky pivot ratio of the scaled moment matrix, in (0, 1];
            a lower bound of ``1 / cond``. Near 0 means a (nearly) singular stencil.
        dim: spatial dimension.
        variant: ``"mfpm"`` or ``"msph"``.
    """

    neighbours: jax.Array
    mask: jax.Array
    weights: dict
    h: jax.Array
    pivot: jax.Array
    dim: int
    variant: str

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.weights)

    def apply(self, u) -> dict:
        """Apply every stored operator: ``{name: D_name u}``.

        Args:
            u: ``[N]`` or ``[N, c]`` nodal values.

        Returns:
            dict from derivative name to an array of u's shape.
        """
        return _apply(self.weights, self.neighbours, jnp.asarray(u))


@jax.jit
def _apply(weights: dict, neighbours, u):
    g = u[neighbours]  # [N, K] or [N, K, c]
    if u.ndim == 1:
        return {r: jnp.sum(w * g, axis=1) for r, w in weights.items()}
    return {r: jnp.einsum("nk,nkc->nc", w, g) for r, w in weights.items()}


# -- the JAX kernel ------------------------------------------------------------------------------


def _monomials(d, alphas):
    """W_a(d) = prod_c d_c^alpha_c for each multi-index: list of ``[..., K]`` arrays."""
    out = []
    for a in alphas:
        term = jnp.ones_like(d[..., 0])
        for c, p in enumerate(a):
            for _ in range(p):
                term = term * d[..., c]
        out.append(term)
    return out


# Rows per block of the row loop: about 48k neighbour entries, so that a block's [rows, K]
# temporaries stay in cache (4096 rows at K = 12, 2048 at K = 30). Up to _DIRECT_ENTRIES
# neighbour entries in all, one block without the loop is faster.
_BLOCK_ENTRIES = 49152
_DIRECT_ENTRIES = 1 << 18


def _block_rows(k: int) -> int:
    return 1 << max(8, round(math.log2(_BLOCK_ENTRIES / k)))


@functools.partial(jax.jit, static_argnames=("names", "variant", "kernel"))
def build_weights(centres, nbr_points, w, *, names, variant="mfpm", kernel=False):
    """Operator weights for a batch of particles (the jitted, differentiable kernel).

    Args:
        centres: ``[R, dim]`` particle positions x_i.
        nbr_points: ``[R, K, dim]`` neighbour positions, self in column 0.
        w: ``[R, K]`` projection weights (volumes), 0 on padding. Their scale cancels.
        names: derivatives to return (static); any subset of :func:`derivative_names`.
        variant: ``"mfpm"`` or ``"msph"``.
        kernel: multiply the weights by ``exp(-(|d|/h_i)^2)``.

    Returns:
        ``(weights, h, pivot)``: dict name -> ``[R, K]``, ``[R]`` local lengths and ``[R]``
        smallest pivot ratios.
    """
    rows, k = centres.shape[0], nbr_points.shape[1]
    block = functools.partial(_build_block, names=names, variant=variant, kernel=kernel)
    c = _block_rows(k)
    if rows <= c or rows * k <= _DIRECT_ENTRIES:
        return block(centres, nbr_points, w)
    # Row blocks in a loop, written in place into the outputs: every temporary is [c, K]
    # and stays in cache, and only the outputs are touched in main memory. The last block
    # is aligned to the end (rows it shares with the one before are recomputed, identically).
    leaves, tree = jax.tree.flatten(jax.eval_shape(block, centres[:c], nbr_points[:c], w[:c]))
    # Distinct fill values: XLA would merge equal ones into one buffer plus copies.
    init = [jnp.full((rows,) + x.shape[1:], float(i), x.dtype) for i, x in enumerate(leaves)]

    def body(b, acc):
        s = jnp.minimum(b * c, rows - c)
        cut = lambda a: jax.lax.dynamic_slice_in_dim(a, s, c)
        res = jax.tree.leaves(block(cut(centres), cut(nbr_points), cut(w)))
        return [jax.lax.dynamic_update_slice_in_dim(a, r, s, 0) for a, r in zip(acc, res)]

    out = jax.lax.fori_loop(0, -(-rows // c), body, init)
    return jax.tree.unflatten(tree, out)


def _build_block(centres, nbr_points, w, *, names, variant, kernel):
    """:func:`build_weights` on one block of rows.

    Written for XLA on CPU, which fuses cheap elementwise producers into every consumer (an
    ``[R]`` value used by an ``[R, K]`` expression is recomputed K times) and duplicates them
    across consumers: the divides below are deliberate, since a divide counts as expensive
    and is computed once (replacing them by reciprocal multiplies measured slower).
    """
    dim = centres.shape[-1]
    k = nbr_points.shape[1]
    unknowns = derivative_names(dim, variant)
    d = nbr_points - centres[:, None, :]
    valid = w > 0
    r2 = jnp.sum(d * d, axis=-1)
    # sqrt has an infinite derivative at 0 (self, padding): guard it so grads stay finite.
    r = jnp.where(valid & (r2 > 0), jnp.sqrt(jnp.where(r2 > 0, r2, 1.0)), 0.0)
    n_nbr = jnp.maximum(jnp.sum(valid & (r2 > 0), axis=1), 1)
    h = jnp.sum(r, axis=1) / n_nbr
    w = w / jnp.max(w, axis=1, keepdims=True)
    if kernel:
        w = w * jnp.exp(-((r / h[:, None]) ** 2))

    # Unknowns that are not requested go first (their rows of M^{-1} are not needed).
    order = [u for u in unknowns if u not in names] + [u for u in unknowns if u in names]
    m = len(order)
    W = _monomials(d / h[:, None, None], [_alpha(u, dim) for u in order])  # m x [R, K]
    B = [w * Wa for Wa in W]
    M = {(a, b): jnp.sum(B[a] * W[b], axis=1) for a in range(m) for b in range(a + 1)}
    S = [jnp.sum(Ba, axis=1) for Ba in B]  # row sums of B, for the row-sum correction

    # Unrolled Cholesky M = L L^T on [R] arrays (M is SPD when A_i is non-singular).
    L, pivots = {}, []
    for j in range(m):
        s = M[j, j] - sum((L[j, i] ** 2 for i in range(j)), start=0.0)
        pivots.append(s / M[j, j])
        L[j, j] = jnp.sqrt(jnp.maximum(s, 1e-30 * M[j, j] + 1e-300))
        for i in range(j + 1, m):
            t = M[i, j] - sum((L[i, q] * L[j, q] for q in range(j)), start=0.0)
            L[i, j] = t / L[j, j]
    # X = L^{-1} (lower triangular), so M^{-1} = X^T X: rows of M^{-1} are [R] scalars per
    # particle, and each output is one pass G_r = sum_b (M^{-1})_rb B_b over [R, K].
    X = {}
    for j in range(m):
        X[j, j] = 1.0 / L[j, j]
        for i in range(j + 1, m):
            X[i, j] = -sum(L[i, q] * X[q, j] for q in range(j, i)) / L[i, i]

    col0 = jnp.arange(k) == 0
    out = {}
    for i in range(m - len(names), m):
        alpha = _alpha(order[i], dim)
        fact = float(np.prod([math.factorial(a) for a in alpha])) if alpha else 1.0
        minv = [sum(X[q, i] * X[q, b] for q in range(max(i, b), m)) for b in range(m)]
        hp = h ** sum(alpha) / fact  # weights scale back by fact / h^|alpha|
        g = sum((minv[b] / hp)[:, None] * B[b] for b in range(m))
        if variant == "mfpm":
            # The delta_ij term: u_i is not an unknown, so each row sums to zero. The row sum
            # sum_b (M^{-1})_rb S_b is known per particle, so no reduction over g is needed.
            total = sum(minv[b] * S[b] for b in range(m)) / hp
            g = g - jnp.where(col0, total[:, None], 0.0)
        out[order[i]] = g
    pivot = functools.reduce(jnp.minimum, pivots)
    return {u: out[u] for u in unknowns if u in names}, h, pivot


# -- public builder ------------------------------------------------------------------------------


def operators(
    points,
    neighbours,
    volumes=None,
    mask=None,
    *,
    derivatives=None,
    variant: str = "mfpm",
    kernel: bool = False,
    check: bool = True,
) -> Operators:
    """Build MFPM derivative operators on a fixed neighbour table.

    ``D_r u (x_i) = sum_j D_{r,ij} u_j`` with the weights of paper eqs. (6)-(7), computed by a
    jitted, batched kernel. Differentiable with respect to ``points`` (and ``volumes``) with the
    table held fixed.

    Args:
        points: ``[N, dim]`` coordinates, numpy or JAX (may be traced).
        neighbours: ``[N, K]`` int neighbour table with self in column 0
            (:func:`mfpm_jax.neighbours` or :func:`mfpm_jax.knn`).
        volumes: ``[N]`` particle volumes used as projection weights, or None for unit weights.
        mask: ``[N, K]`` bool validity mask, or None (all valid).
        derivatives: names to build (e.g. ``("xx", "yy", "xy")``), or None for all of
            :func:`derivative_names`. Fewer names cost less.
        variant: ``"mfpm"`` (the paper: u_i is not an unknown) or ``"msph"`` (u_i is an unknown
            too, adding a ``"value"`` operator; matrices of size 3, 6 and 10).
        kernel: also weight by the smooth kernel ``exp(-(|d|/h_i)^2)``.
        check: on concrete inputs, raise ``ValueError`` for singular moment matrices.

    Returns:
        :class:`Operators`.

    Example:
        >>> idx, mask = mf.neighbours(p, 9)
        >>> ops = mf.operators(p, idx, mf.voronoi_volumes(p), mask)
        >>> ops.apply(u)["xx"]
    """
    if variant not in ("mfpm", "msph"):
        raise ValueError(f"operators: `variant` = {variant!r}; use 'mfpm' or 'msph'.")
    traced = is_traced(points)
    pts = points if traced else check_points(points, "operators")
    n, dim = pts.shape
    nbr = np.asarray(host_array(neighbours, "neighbours", "operators"), dtype=np.int64)
    if nbr.ndim != 2 or nbr.shape[0] != n:
        raise ValueError(
            f"operators: `neighbours` has shape {nbr.shape}; expected [N, K] with N = {n}."
        )
    if nbr.min() < 0 or nbr.max() >= n:
        raise ValueError("operators: `neighbours` holds indices outside [0, N).")
    if not np.array_equal(nbr[:, 0], np.arange(n)):
        raise ValueError("operators: `neighbours[:, 0]` must be the particle itself (self first).")
    if mask is None:
        mask = np.ones(nbr.shape, dtype=bool)
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != nbr.shape:
        raise ValueError(f"operators: `mask` has shape {mask.shape}; expected {nbr.shape}.")
    all_names = derivative_names(dim, variant)
    names = all_names if derivatives is None else tuple(derivatives)
    unknown = [r for r in names if r not in all_names]
    if unknown or not names:
        raise ValueError(
            f"operators: `derivatives` {unknown or names} not available in {dim}D; "
            f"choose from {all_names}."
        )
    m = len(all_names)
    counts = mask.sum(axis=1) - (variant == "mfpm")
    few = np.flatnonzero(counts < m)
    if few.size:
        raise ValueError(
            f"operators: particle(s) {head(few)} have {int(counts.min())} neighbour(s) but the "
            f"{dim}D {variant} moment matrix has {m} unknowns; increase k to at least "
            f"{m + (variant == 'mfpm')}."
        )
    dtype = jnp.result_type(float)
    x = jnp.asarray(pts, dtype=dtype)
    if volumes is None:
        vol = jnp.ones((n,), dtype)
    else:
        vol = volumes if is_traced(volumes) else host_array(volumes, "volumes", "operators")
        if vol.shape != (n,):
            raise ValueError(f"operators: `volumes` has shape {vol.shape}; expected ({n},).")
        if not is_traced(vol) and not (np.all(np.isfinite(vol)) and np.all(vol > 0)):
            bad = np.flatnonzero(~(np.isfinite(vol) & (vol > 0)))
            raise ValueError(f"operators: `volumes` must be finite and > 0; see {head(bad)}.")
        vol = jnp.asarray(vol, dtype)
    nbr_j, mask_j = jnp.asarray(nbr, jnp.int32), jnp.asarray(mask)
    w = jnp.where(mask_j, vol[nbr_j], 0.0)
    if variant == "mfpm":
        w = w.at[:, 0].set(0.0)  # self adds nothing to the MFPM moments (d = 0)
    weights, h, pivot = build_weights(
        x, x[nbr_j], w, names=names, variant=variant, kernel=bool(kernel)
    )
    ops = Operators(nbr_j, mask_j, weights, h, pivot, dim, variant)
    if check and not traced and not is_traced(volumes):
        check_stencils(np.asarray(pts), nbr, mask, np.asarray(pivot), variant)
    return ops


def check_stencils(points, nbr, mask, pivot, variant="mfpm") -> None:
    """Raise ``ValueError`` naming particles whose moment matrix is (nearly) singular."""
    bad = np.flatnonzero(~(pivot > SINGULAR_PIVOT))
    if not bad.size:
        return
    i = int(bad[0])
    sel = nbr[i][mask[i]]
    d = points[sel] - points[i]
    dim = points.shape[1]
    rank = np.linalg.matrix_rank(d, tol=1e-9 * (np.abs(d).max() or 1.0)) if len(d) else 0
    if rank < dim:
        cause = {1: "all neighbours coincide", 2: "collinear neighbours",
                 3: "coplanar neighbours"}[dim]  # fmt: skip
    else:
        cause = "neighbours too few or badly spread for a quadratic fit"
    raise ValueError(
        f"operators: singular moment matrix at particle(s) {head(bad)} (pivot ratio "
        f"{float(np.nan_to_num(pivot[i])):.2e} at particle {i}); likely cause: {cause}. "
        f"Increase k or spread the particles."
    )


def condition_numbers(ops: Operators, points, volumes=None) -> np.ndarray:
    """Exact 2-norm condition numbers of the scaled moment matrices (host, numpy).

    Args:
        ops: operators built on ``points``.
        points: ``[N, dim]``.
        volumes: the ``[N]`` volumes used for ``ops`` (None for unit weights).

    Returns:
        ``[N]`` condition numbers of ``M_i = sum_j w_ij W(d_j / h_i) W(d_j / h_i)^T``.
    """
    p = np.asarray(points, dtype=np.float64)
    nbr, mask = np.asarray(ops.neighbours), np.asarray(ops.mask)
    dim = p.shape[1]
    alphas = [_alpha(u, dim) for u in derivative_names(dim, ops.variant)]
    d = (p[nbr] - p[:, None, :]) / np.asarray(ops.h)[:, None, None]
    vol = np.ones(len(p)) if volumes is None else np.asarray(volumes, dtype=np.float64)
    w = np.where(mask, vol[nbr], 0.0)
    if ops.variant == "mfpm":
        w[:, 0] = 0.0
    W = np.stack([np.prod([d[..., c] ** a[c] for c in range(dim)], axis=0) for a in alphas], -1)
    M = np.einsum("nk,nka,nkb->nab", w, W, W)
    return np.linalg.cond(M)

