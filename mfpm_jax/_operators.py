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

__all__ = ["Operators", "operators", "derivative_names", "condition_numbers", "min_neighbours"]

# Multi-indices in the paper's order (eq. 5 and its 2D reduction k = 1, 2, 4, 5, 7).
_ALPHAS = {
    1: {"x": (1,), "xx": (2,)},
    2: {"x": (1, 0), "y": (0, 1), "xx": (2, 0), "yy": (0, 2), "xy": (1, 1)},
    3: {
        "x": (1, 0, 0),
        "y": (0, 1, 0),
        "z": (0, 0, 1),
        "xx": (2, 0, 0),
        "yy": (0, 2, 0),
        "zz": (0, 0, 2),
        "xy": (1, 1, 0),
        "yz": (0, 1, 1),
        "xz": (1, 0, 1),
    },
}

# Below this pivot ratio (pivot / diagonal, <= 1/cond) a moment matrix counts as singular.
SINGULAR_PIVOT = 1e-10


def derivative_names(dim: int, variant: str = "mfpm") -> tuple[str, ...]:
    """The unknowns of the moment system: ``("x", "xx")`` in 1D, five in 2D, nine in 3D.

    The MSPH variant prepends ``"value"``.
    """
    names = tuple(_ALPHAS[dim])
    return ("value",) + names if variant == "msph" else names


ORDERS = (2, 3, 4)


def _alpha(name: str, dim: int) -> tuple[int, ...]:
    if name == "value":
        return (0,) * dim
    if name in _ALPHAS[dim]:
        return _ALPHAS[dim][name]
    return tuple(name.count(c) for c in "xyz"[:dim])


def _name(alpha) -> str:
    return "".join(c * a for c, a in zip("xyz", alpha))


@functools.cache
def unknowns(dim: int, variant: str = "mfpm", order: int = 2) -> tuple[str, ...]:
    """Every Taylor coefficient of the moment system at ``order``, in solve order.

    The paper's first and second derivatives (:func:`derivative_names`) come first; orders 3
    and 4 append every monomial of degree 3 (and 4), named by their letters (``"xxy"``). Only
    the derivative names are ever returned as operators: the higher terms are unknowns that
    absorb the Taylor remainder, which is what makes the first and second derivatives exact for
    polynomials of degree ``order``.
    """
    names = list(derivative_names(dim, variant))
    for degree in range(3, order + 1):
        for a in sorted(_monomial_exponents(dim, degree), reverse=True):
            names.append(_name(a))
    return tuple(names)


def _monomial_exponents(dim: int, degree: int):
    if dim == 1:
        return [(degree,)]
    return [
        (a,) + rest for a in range(degree + 1) for rest in _monomial_exponents(dim - 1, degree - a)
    ]


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["neighbours", "mask", "weights", "h", "pivot"],
    meta_fields=["dim", "variant", "order"],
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
        pivot: ``[N]`` an estimate of ``1 / cond`` of the scaled moment matrix, in (0, 1]
            (order 2: the smallest Cholesky pivot ratio; orders 3, 4: ``1 / trace(S^-1)``,
            see :func:`build_weights`). Near 0 means a (nearly) singular stencil.
        dim: spatial dimension.
        variant: ``"mfpm"`` or ``"msph"``.
        order: degree of the Taylor fit (2, 3 or 4).
    """

    neighbours: jax.Array
    mask: jax.Array
    weights: dict
    h: jax.Array
    pivot: jax.Array
    dim: int
    variant: str
    order: int = 2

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
# Order 2 solves its moment systems (2, 5, 9 terms) by the entry-unrolled Cholesky. Orders 3
# and 4 (3-34 terms) use batched products (`_build_block_dense`): the unrolled program grows
# like m^3, and at 2D order 4 it compiled 5x slower (benchmarks/README.md, High-order operators).
_UNROLL_MAX_ORDER = 2
_DIRECT_ENTRIES = 1 << 18


def _block_rows(k: int) -> int:
    return 1 << max(8, round(math.log2(_BLOCK_ENTRIES / k)))


# Rows per block of the order-3/4 kernel: about 2^19 entries of its [rows, m, K] monomials
# (1024 rows in 2D at order 4 and K = 37, 128 in 3D at K = 90). Its temporaries are m times
# those of order 2, and larger blocks measured slower in 3D; so above one block it always loops.
_DENSE_BLOCK_ENTRIES = 1 << 19


def _dense_block_rows(k: int, m: int) -> int:
    return 1 << max(6, round(math.log2(_DENSE_BLOCK_ENTRIES / (k * m))))


@functools.partial(jax.jit, static_argnames=("names", "variant", "kernel", "order"))
def build_weights(centres, nbr_points, w, *, names, variant="mfpm", kernel=False, order=2):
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
        pivots, estimates of ``1 / cond`` of the Jacobi-scaled moment matrix ``S`` (size m,
        unit diagonal, so ``1 <= lambda_max <= m``): at order 2 the smallest Cholesky pivot
        ratio (``>= lambda_min``), at orders 3 and 4 ``1 / trace(S^-1)``, which lies in
        ``[lambda_min / m, lambda_min]``; so there ``cond(S) > c`` implies ``pivot < m / c``,
        an exact screen for the stencil growth.
    """
    fetch = lambda cut: (cut(centres), cut(nbr_points), cut(w))
    return _blocked(
        fetch,
        centres.shape[0],
        nbr_points.shape[1],
        centres.shape[-1],
        names=names,
        variant=variant,
        kernel=kernel,
        order=order,
    )


@functools.partial(jax.jit, static_argnames=("names", "variant", "kernel", "order"))
def build_weights_on_table(x, nbr, w, *, names, variant="mfpm", kernel=False, order=2):
    """:func:`build_weights` for the rows of a neighbour table, gathering inside the kernel.

    Each row block gathers its own positions, so the ``[R, K, dim]`` neighbour coordinates are
    never written to memory as a whole.

    Args:
        x: ``[N, dim]`` all positions.
        nbr: ``[R, K]`` int32 neighbour indices of the rows, self in column 0.
        w: ``[R, K]`` projection weights, 0 on padding (and, for MFPM, on self).
        names, variant, kernel, order: as :func:`build_weights`.
    """
    fetch = lambda cut: (x[cut(nbr)[:, 0]], x[cut(nbr)], cut(w))
    return _blocked(
        fetch,
        nbr.shape[0],
        nbr.shape[1],
        x.shape[-1],
        names=names,
        variant=variant,
        kernel=kernel,
        order=order,
    )


def _blocked(fetch, rows, k, dim, *, names, variant, kernel, order):
    """Run the row kernel on ``fetch(cut)`` (the inputs of a row slice ``cut``) by blocks."""
    if order <= _UNROLL_MAX_ORDER:
        kern, c = _build_block, _block_rows(k)
    else:
        kern, c = _build_block_dense, _dense_block_rows(k, len(unknowns(dim, variant, order)))
    block = functools.partial(kern, names=names, variant=variant, kernel=kernel, order=order)
    if rows <= c or (order <= _UNROLL_MAX_ORDER and rows * k <= _DIRECT_ENTRIES):
        return block(*fetch(lambda a: a))
    # Row blocks in a loop, written in place into the outputs: every temporary is [c, K]
    # and stays in cache, and only the outputs are touched in main memory. The last block
    # is aligned to the end (rows it shares with the one before are recomputed, identically).
    first = fetch(lambda a: a[:c])
    leaves, tree = jax.tree.flatten(jax.eval_shape(block, *first))
    # Distinct fill values: XLA would merge equal ones into one buffer plus copies.
    init = [jnp.full((rows,) + x.shape[1:], float(i), x.dtype) for i, x in enumerate(leaves)]

    def body(b, acc):
        s = jnp.minimum(b * c, rows - c)
        res = jax.tree.leaves(block(*fetch(lambda a: jax.lax.dynamic_slice_in_dim(a, s, c))))
        return [jax.lax.dynamic_update_slice_in_dim(a, r, s, 0) for a, r in zip(acc, res)]

    out = jax.lax.fori_loop(0, -(-rows // c), body, init)
    return jax.tree.unflatten(tree, out)


def _scaled_offsets(centres, nbr_points, w, kernel):
    """Offsets ``d = x_j - x_i``, local lengths ``h_i`` and normalised (kernel) weights."""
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
    return h, w, d


def _factorial(alpha) -> float:
    return float(np.prod([math.factorial(a) for a in alpha]))


def _build_block(centres, nbr_points, w, *, names, variant, kernel, order=2):
    """:func:`build_weights` on one block of rows.

    Written for XLA on CPU, which fuses cheap elementwise producers into every consumer (an
    ``[R]`` value used by an ``[R, K]`` expression is recomputed K times) and duplicates them
    across consumers: the divides below are deliberate, since a divide counts as expensive
    and is computed once (replacing them by reciprocal multiplies measured slower).
    """
    dim = centres.shape[-1]
    k = nbr_points.shape[1]
    terms = unknowns(dim, variant, order)
    h, w, d = _scaled_offsets(centres, nbr_points, w, kernel)

    # Unknowns that are not requested go first (their rows of M^{-1} are not needed).
    seq = [u for u in terms if u not in names] + [u for u in terms if u in names]
    m = len(seq)
    W = _monomials(d / h[:, None, None], [_alpha(u, dim) for u in seq])  # m x [R, K]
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
        alpha = _alpha(seq[i], dim)
        fact = _factorial(alpha)
        minv = [sum(X[q, i] * X[q, b] for q in range(max(i, b), m)) for b in range(m)]
        hp = h ** sum(alpha) / fact  # weights scale back by fact / h^|alpha|
        g = sum((minv[b] / hp)[:, None] * B[b] for b in range(m))
        if variant == "mfpm":
            # The delta_ij term: u_i is not an unknown, so each row sums to zero. The row sum
            # sum_b (M^{-1})_rb S_b is known per particle, so no reduction over g is needed.
            total = sum(minv[b] * S[b] for b in range(m)) / hp
            g = g - jnp.where(col0, total[:, None], 0.0)
        out[seq[i]] = g
    if order == 2:
        pivot = functools.reduce(jnp.minimum, pivots)
    else:
        # trace(S^-1) of the Jacobi-scaled S = D^-1/2 M D^-1/2 is sum_i M_ii (M^-1)_ii: a
        # bound on the conditioning that the stencil growth can rely on (see `_pivot_doc`).
        tr = sum(M[i, i] * sum(X[q, i] ** 2 for q in range(i, m)) for i in range(m))
        pivot = 1.0 / tr
    return {u: out[u] for u in terms if u in names}, h, pivot


def _graded_monomials(d, order):
    """Every monomial of degree 1..order of the offsets ``d`` ``[R, dim, K]``, by degree.

    Each degree is the one below times one coordinate (``d_c`` times the monomials of the
    lower degree that hold no coordinate before ``c``), so every term costs one multiply and
    the degrees are stacked once: ``([R, m, K], exponents)``.
    """
    dim = d.shape[1]
    prev_e = [tuple(int(i == c) for i in range(dim)) for c in range(dim)]
    blocks, exps, prev = [d], list(prev_e), d
    for _ in range(2, order + 1):
        parts, next_e = [], []
        for c in range(dim):
            lo = next(i for i, e in enumerate(prev_e) if not any(e[:c]))
            parts.append(d[:, c : c + 1] * prev[:, lo:])
            next_e += [tuple(v + (q == c) for q, v in enumerate(e)) for e in prev_e[lo:]]
        prev, prev_e = jnp.concatenate(parts, axis=1), next_e
        blocks.append(prev)
        exps += next_e
    return jnp.concatenate(blocks, axis=1), exps


def _lower_inverse(L):
    """Inverse of a batch of lower-triangular ``[R, m, m]`` matrices by 2 x 2 blocks,

        [[A, 0], [C, D]]^-1 = [[A^-1, 0], [-D^-1 C A^-1, D^-1]],

    so that the work is batched matrix products (fast on every backend) rather than one
    triangular-solve library call per matrix.
    """
    m = L.shape[-1]
    if m == 1:
        return 1.0 / L
    h = m // 2
    a, d = _lower_inverse(L[:, :h, :h]), _lower_inverse(L[:, h:, h:])
    c = -jnp.matmul(d, jnp.matmul(L[:, h:, :h], a))
    zero = jnp.zeros((L.shape[0], h, m - h), L.dtype)
    return jnp.concatenate(
        [jnp.concatenate([a, zero], axis=2), jnp.concatenate([c, d], axis=2)], axis=1
    )


def _build_block_dense(centres, nbr_points, w, *, names, variant, kernel, order):
    """:func:`_build_block` for the larger moment systems of orders 3 and 4 (3 to 34 terms).

    Unrolling the Cholesky factorisation entry by entry, as :func:`_build_block` does, grows
    the program like m^3, and its compile time with it. Here every step is a batched product
    over the block: the monomials ``W`` ``[R, m, K]`` (by degree, see
    :func:`_graded_monomials`), the moments ``M = (w W) W^T``, the Jacobi-scaled
    ``S = D^-1/2 M D^-1/2 = L L^T`` (batched LAPACK Cholesky), ``X = L^-1`` by 2 x 2 blocks
    (:func:`_lower_inverse`), the requested rows of ``M^-1 = D^-1/2 X^T X D^-1/2`` and the
    weights ``M^-1 (w W)``. The pivot is ``1 / trace(S^-1) = 1 / |X|_F^2``, as in
    :func:`_build_block` at orders 3, 4.
    """
    dim = centres.shape[-1]
    k = nbr_points.shape[1]
    h, w, d = _scaled_offsets(centres, nbr_points, w, kernel)
    W, exps = _graded_monomials(jnp.swapaxes(d / h[:, None, None], 1, 2), order)
    if variant == "msph":
        W = jnp.concatenate([jnp.ones_like(W[:, :1]), W], axis=1)
        exps = [(0,) * dim] + exps
    m = len(exps)
    B = w[:, None, :] * W  # [R, m, K]
    M = jnp.einsum("rak,rbk->rab", B, W)
    diag = jnp.diagonal(M, axis1=1, axis2=2)
    dg = 1.0 / jnp.sqrt(jnp.where(diag > 0, diag, 1.0))  # [R, m]
    S = M * dg[:, :, None] * dg[:, None, :]
    # The floor keeps a singular stencil's factor finite; its pivot rejects it afterwards.
    L = jnp.linalg.cholesky(S + 1e-14 * jnp.eye(m, dtype=S.dtype))
    X = _lower_inverse(L)
    sel = np.array([exps.index(_alpha(u, dim)) for u in names])
    # Rows of S^-1 for the requested terms, scaled back to M^-1 and by h^|alpha| / alpha!.
    scale = jnp.stack([h ** sum(exps[i]) / _factorial(exps[i]) for i in sel], axis=-1)
    minv = jnp.matmul(jnp.swapaxes(X[:, :, sel], 1, 2), X)  # [R, n_req, m]
    minv = minv * (dg[:, sel] / scale)[:, :, None] * dg[:, None, :]
    g = jnp.matmul(minv, B)  # [R, n_req, K]
    if variant == "mfpm":
        g = g - jnp.where(jnp.arange(k) == 0, jnp.sum(g, axis=2, keepdims=True), 0.0)
    pivot = 1.0 / jnp.sum(X * X, axis=(1, 2))
    return {u: g[:, j] for j, u in enumerate(names)}, h, pivot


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
    order: int = 2,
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
        order: degree of the Taylor fit, 2 (the paper), 3 or 4. Every order returns the same
            first and second derivatives; at order p they are exact for polynomials of degree
            p, so first derivatives converge like h^p and second like h^(p-1). The moment
            system has every monomial of degree 1..p (2D: 5, 9, 14 terms; 3D: 9, 19, 34), so
            the stencils need more neighbours (see :func:`min_neighbours`).

    Returns:
        :class:`Operators`.

    Example:
        >>> idx, mask = mf.neighbours(p, 9)
        >>> ops = mf.operators(p, idx, mf.voronoi_volumes(p), mask)
        >>> ops.apply(u)["xx"]
    """
    if variant not in ("mfpm", "msph"):
        raise ValueError(f"operators: `variant` = {variant!r}; use 'mfpm' or 'msph'.")
    order = check_order(order, "operators")
    traced = is_traced(points)
    pts = points if traced else check_points(points, "operators")
    n, dim = pts.shape
    if is_traced(neighbours):
        host_array(neighbours, "neighbours", "operators")  # raises: tables are host-side
    nbr = np.asarray(neighbours)
    if nbr.ndim != 2 or nbr.shape[0] != n:
        raise ValueError(
            f"operators: `neighbours` has shape {nbr.shape}; expected [N, K] with N = {n}."
        )
    if not np.issubdtype(nbr.dtype, np.integer):
        raise ValueError(f"operators: `neighbours` has dtype {nbr.dtype}; expected integers.")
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
    m = len(unknowns(dim, variant, order))
    counts = mask.sum(axis=1) - (variant == "mfpm")
    few = np.flatnonzero(counts < m)
    if few.size:
        raise ValueError(
            f"operators: particle(s) {head(few)} have {int(counts.min())} neighbour(s) but the "
            f"{dim}D order-{order} {variant} moment matrix has {m} unknowns; increase k to at "
            f"least {min_neighbours(dim, variant, order)}."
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
    weights, h, pivot = _table_weights(
        x, nbr_j, mask_j, vol, names=names, variant=variant, kernel=bool(kernel), order=order
    )
    ops = Operators(nbr_j, mask_j, weights, h, pivot, dim, variant, order)
    if check and not traced and not is_traced(volumes):
        check_stencils(np.asarray(pts), nbr, mask, np.asarray(pivot), variant, order)
    return ops


@functools.partial(jax.jit, static_argnames=("names", "variant", "kernel", "order"))
def _table_weights(x, nbr, mask, vol, *, names, variant, kernel, order):
    w = jnp.where(mask, vol[nbr], 0.0)
    if variant == "mfpm":
        w = w.at[:, 0].set(0.0)  # self adds nothing to the MFPM moments (d = 0)
    return build_weights_on_table(
        x, nbr, w, names=names, variant=variant, kernel=kernel, order=order
    )


def check_order(order, func: str) -> int:
    """Validate a Taylor order (2, 3 or 4)."""
    if isinstance(order, bool) or order not in ORDERS:
        raise ValueError(f"{func}: `order` = {order!r}; use 2 (the paper), 3 or 4.")
    return int(order)


def min_neighbours(dim: int, variant: str = "mfpm", order: int = 2) -> int:
    """The fewest neighbours (self included) a stencil of this order can have."""
    return len(unknowns(dim, variant, order)) + (variant == "mfpm")


def check_stencils(points, nbr, mask, pivot, variant="mfpm", order=2) -> None:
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
        cause = {1: "all neighbours coincide", 2: "collinear neighbours", 3: "coplanar neighbours"}[
            dim
        ]
    else:
        fit = {2: "quadratic", 3: "cubic", 4: "quartic"}[order]
        cause = f"neighbours too few or badly spread for a {fit} fit"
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
    alphas = [_alpha(u, dim) for u in unknowns(dim, ops.variant, ops.order)]
    d = (p[nbr] - p[:, None, :]) / np.asarray(ops.h)[:, None, None]
    vol = np.ones(len(p)) if volumes is None else np.asarray(volumes, dtype=np.float64)
    w = np.where(mask, vol[nbr], 0.0)
    if ops.variant == "mfpm":
        w[:, 0] = 0.0
    W = np.stack([np.prod([d[..., c] ** a[c] for c in range(dim)], axis=0) for a in alphas], -1)
    M = np.einsum("nk,nka,nkb->nab", w, W, W)
    return np.linalg.cond(M)
