"""Assembly of the collocated system K s = f.

The sparsity pattern is fixed once in numpy from the neighbour table and the row plan; the
values are computed in JAX from the operator weights and the material, so they are traceable
(jit, grad, vmap over material and loads).

Navier row for component c at interior particle i (paper eq. 10, static part):

    (L s)_{i,c} = sum_j sum_e [mu delta_ce (sum_d D_dd,ij) + (lam + mu) D_ce,ij] s_{j,e}.

Traction row with direction beta and normal n at boundary particle i:

    beta . (sigma n) = sum_j sum_e sum_b D_b,ij C_eb s_{j,e},
    C_eb = lam (beta . n) delta_eb + mu beta_e n_b + mu n_e beta_b.

Value row: alpha . s_i. Unknowns are interleaved: dof = particle * dim + component.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp

from ._rows import RowPlan

__all__ = [
    "Pattern",
    "boundary_sources",
    "build_pattern",
    "equilibrated_values",
    "matrix_values",
    "navier_block",
    "second_names",
    "first_names",
    "value_blocks",
]

_AX = "xyz"


def first_names(dim: int) -> tuple[str, ...]:
    return tuple(_AX[:dim])


def second_name(c: int, e: int) -> str:
    a, b = sorted((c, e))
    return {(0, 2): "xz"}.get((a, b), _AX[a] + _AX[b])


def second_names(dim: int) -> tuple[str, ...]:
    return tuple(dict.fromkeys(second_name(c, e) for c in range(dim) for e in range(c, dim)))


INDEX_INT32_LIMIT = 2**31  # index arrays are int32 when every index is below this


@dataclasses.dataclass(frozen=True, eq=False)
class Pattern:
    """Fixed sparsity of K (host arrays) and the map from block values to CSR data.

    Attributes:
        shape: ``(N dim, N dim)``.
        indptr, indices: CSR structure (numpy; like every index array here int32 where all
            indices fit, else int64).
        row_ids: ``[nnz]`` row of each CSR entry (a property: kept where the general path
            needs it for the row scaling, derived from ``indptr`` on the direct path, where
            it would be one more nnz-long array resident for every discretisation).
        n_keep, t_keep: flat positions kept from the dense Navier ``[nI, dim, K, dim]`` and
            traction ``[nT, K, dim]`` value blocks (padding dropped).
        to_csr: ``[n_coo]`` CSR position of each kept COO entry (duplicates summed).
        t_unique: ``[nT]`` position of each traction row's particle in ``plan.traction_particles``.
        from_blocks: ``[nnz]`` position of each CSR entry in the flat Navier, traction and value
            blocks laid end to end, where every entry has one source (:func:`build_pattern`'s
            direct path): the CSR data is then one gather of the blocks instead of a
            scatter-add, and ``n_keep``, ``t_keep`` and ``to_csr`` are empty. None otherwise.
        row_source: ``[N dim]`` on the direct path, the place of each CSR row among the
            blocks' rows laid end to end (Navier ``[nI, dim]``, traction ``[nT]``, value
            ``[nV]``; each row has exactly one): the row scaling then comes from the blocks
            (:func:`equilibrated_values`). None otherwise.
    """

    shape: tuple
    indptr: np.ndarray
    indices: np.ndarray
    _row_ids: np.ndarray | None
    n_keep: np.ndarray
    t_keep: np.ndarray
    to_csr: np.ndarray
    t_unique: np.ndarray
    from_blocks: np.ndarray | None = None
    row_source: np.ndarray | None = None

    @property
    def nnz(self) -> int:
        return len(self.indices)

    @property
    def row_ids(self) -> np.ndarray:
        if self._row_ids is not None:
            return self._row_ids
        indptr = np.asarray(self.indptr)
        return np.repeat(np.arange(self.shape[0], dtype=self.indices.dtype), np.diff(indptr))


def build_pattern(nbr: np.ndarray, mask: np.ndarray, plan: RowPlan, dim: int) -> Pattern:
    """Fix the sparsity pattern of K from the neighbour table (numpy).

    Every equation has one row source (a Navier, traction or value row) and no stencil lists a
    neighbour twice, so a row's CSR entries are its particle's neighbours in index order,
    each with its ``dim`` components: the CSR position of every value-block entry follows from
    one sort of each (short) neighbour row, with no global sort of the COO entries, and each
    block is written pair by pair, without its padding (on a host where fresh memory is slow
    to map, nnz-long temporaries dominate).
    Anything else (a repeated neighbour, two rows on one equation) goes through the general
    COO -> CSR path, which sums repeated pairs.
    """
    n, K = nbr.shape
    ndof = n * dim
    I, tp, vp = plan.interior, plan.t_particle, plan.v_particle
    shape_n = (len(I), dim, K, dim)
    cnt = mask.sum(axis=1)
    n_coo = int(cnt[I].sum()) * dim * dim + int(cnt[tp].sum()) * dim + len(vp) * dim
    # int32 wherever every index fits (the flat value blocks included): half the memory of the
    # nnz-long arrays, and scipy keeps int32 CSR indices as they are (no conversion copy).
    n_flat = int(np.prod(shape_n)) + len(tp) * K * dim + len(vp) * dim  # the blocks end to end
    biggest = max(n_coo, ndof, n_flat)
    idx = np.int32 if biggest < INDEX_INT32_LIMIT else np.int64
    c = np.arange(dim, dtype=idx)
    nav_rows = (I[:, None] * dim + c).astype(idx)  # [nI, dim]
    t_rows = (tp * dim + plan.t_slot).astype(idx)
    v_rows = (vp * dim + plan.v_slot).astype(idx)
    sources = np.bincount(np.concatenate([nav_rows.ravel(), t_rows, v_rows]), minlength=ndof)
    empty = sources == 0  # no row, or a row on a stencil with no entry (self is always one)
    empty[nav_rows[cnt[I] == 0].ravel()] = True
    empty[t_rows[cnt[tp] == 0]] = True
    if np.any(empty):
        raise RuntimeError(f"internal: equations {np.flatnonzero(empty)[:5]} have no entries")
    keyed = np.where(mask, nbr, n)  # padding sorts last
    order = np.argsort(keyed, axis=1)
    ranked = np.take_along_axis(keyed, order, axis=1)
    repeats = np.any((ranked[:, 1:] == ranked[:, :-1]) & (ranked[:, 1:] < n))
    if repeats or sources.max() > 1:
        return _general_pattern(nbr, mask, plan, dim, idx)
    rank = np.empty((n, K), idx)  # rank[p, k]: place of neighbour k in p's sorted stencil
    np.put_along_axis(rank, order, np.arange(K, dtype=idx)[None, :], axis=1)
    lengths = np.empty(ndof, idx)
    lengths[nav_rows] = (cnt[I] * dim)[:, None]
    lengths[t_rows] = cnt[tp] * dim
    lengths[v_rows] = dim
    indptr = np.zeros(ndof + 1, np.int64)
    np.cumsum(lengths, out=indptr[1:])
    start = indptr[:-1].astype(idx)
    nbr_ = nbr.astype(idx)
    indices = np.empty(int(indptr[-1]), idx)
    from_blocks = np.empty(len(indices), idx)
    n_nav = int(np.prod(shape_n))

    def place(rows, r, k, rank_rows, nbr_rows, first, flat):
        """Write one block's entries into ``indices`` and ``from_blocks``.

        ``(r, k)``: the block's kept (row, neighbour) pairs; ``rank_rows``, ``nbr_rows``: its
        rows of ``rank`` and of the table; ``rows``: the CSR rows of its ``[R, dim]``
        equations (Navier) or ``[R]`` single ones (traction); ``flat``: each pair's flat block
        position at component 0, ``first`` the block's offset. The entry of component c and
        column component e lands at ``start[row_c] + rank * dim + e`` (the rows of one
        particle's components are equally long), so each (c, e) is one pass over the pairs.
        """
        p = rows[r] if rows.ndim == 1 else rows[r, 0]
        pos = start[p] + rank_rows[r, k] * idx(dim)  # component 0, column component 0
        cols = nbr_rows[r, k] * idx(dim)
        step = lengths[p]  # from one component's row to the next
        for ci in range(dim if rows.ndim == 2 else 1):
            for ei in range(dim):
                at = pos + idx(ei)
                indices[at] = cols + idx(ei)
                from_blocks[at] = flat + idx(first + ci * K * dim + ei)
            pos += step

    # Navier block [nI, dim(c), K, dim(e)]: pair (i, k) of row c, column e at
    # ((i dim + c) K + k) dim + e
    pi, pk = (a.astype(idx) for a in np.nonzero(mask[I]))
    place(nav_rows, pi, pk, rank[I], nbr_[I], 0, (pi * idx(dim * K) + pk) * idx(dim))
    # Traction block [nT, K, dim(e)]: pair (t, k), column e at n_nav + (t K + k) dim + e
    ti, tk = (a.astype(idx) for a in np.nonzero(mask[tp]))
    place(t_rows, ti, tk, rank[tp], nbr_[tp], n_nav, (ti * idx(K) + tk) * idx(dim))
    # Value block [nV, dim(e)]: the particle's own components, in order
    at = start[v_rows][:, None] + c
    indices[at] = (vp * dim).astype(idx)[:, None] + c
    from_blocks[at] = idx(n_nav + len(tp) * K * dim) + np.arange(len(vp) * dim, dtype=idx).reshape(
        -1, dim
    )
    row_source = np.empty(ndof, idx)  # each row has one source (checked above)
    row_source[np.concatenate([nav_rows.ravel(), t_rows, v_rows])] = np.arange(ndof, dtype=idx)
    e = np.zeros(0, idx)
    return Pattern(
        (ndof, ndof),
        indptr.astype(idx),
        indices,
        None,
        e,
        e,
        e,
        np.searchsorted(plan.traction_particles, tp).astype(idx),
        from_blocks,
        row_source,
    )


def _general_pattern(nbr, mask, plan: RowPlan, dim: int, idx) -> Pattern:
    """:func:`build_pattern` for any row plan: COO entries sorted into CSR, repeats summed."""
    n, K = nbr.shape
    ndof = n * dim
    c = np.arange(dim)
    # Navier block [nI, dim(c), K, dim(e)]
    I = plan.interior
    shape_n = (len(I), dim, K, dim)
    rows_n = np.broadcast_to((I[:, None] * dim + c[None, :])[:, :, None, None], shape_n)
    cols_n = np.broadcast_to((nbr[I][:, :, None] * dim + c)[:, None, :, :], shape_n)
    keep_n = np.broadcast_to(mask[I][:, None, :, None], shape_n)
    # Traction block [nT, K, dim(e)]
    tp = plan.t_particle
    rows_t = np.broadcast_to((tp * dim + plan.t_slot)[:, None, None], (len(tp), K, dim))
    cols_t = nbr[tp][:, :, None] * dim + c[None, None, :]
    keep_t = np.broadcast_to(mask[tp][:, :, None], rows_t.shape)
    # Value block [nV, dim(e)]
    vp = plan.v_particle
    rows_v = np.broadcast_to((vp * dim + plan.v_slot)[:, None], (len(vp), dim))
    cols_v = vp[:, None] * dim + c[None, :]
    n_keep = np.flatnonzero(keep_n.ravel())
    t_keep = np.flatnonzero(keep_t.ravel())
    rows = np.concatenate([rows_n.ravel()[n_keep], rows_t.ravel()[t_keep], rows_v.ravel()])
    cols = np.concatenate([cols_n.ravel()[n_keep], cols_t.ravel()[t_keep], cols_v.ravel()])
    r_u, c_u, to_csr = _coo_to_csr(rows.astype(np.int64), cols.astype(np.int64), ndof)
    counts = np.bincount(r_u, minlength=ndof)
    indptr = np.concatenate([[0], np.cumsum(counts)])
    t_unique = np.searchsorted(plan.traction_particles, tp)
    return Pattern(
        (ndof, ndof),
        indptr.astype(idx),
        c_u.astype(idx),
        r_u.astype(idx),
        n_keep.astype(idx),
        t_keep.astype(idx),
        to_csr.astype(idx),
        t_unique.astype(idx),
    )


def _coo_to_csr(rows, cols, ndof):
    """Unique ``(row, col)`` pairs in CSR order and the CSR position of every COO entry.

    scipy's compiled COO -> CSR conversion does the sorting; each COO entry carries its own
    index as data, which reads back as the permutation when no pair repeats (the usual case:
    a row's neighbours are distinct). Repeated pairs fall back to ``np.unique``.
    """
    n = len(rows)
    ids = np.arange(1, n + 1, dtype=np.float64)  # exact in float64 below 2^53
    a = sp.csr_matrix((ids, (rows, cols)), shape=(ndof, ndof))
    a.sum_duplicates()
    if a.nnz == n:
        a.sort_indices()
        to_csr = np.empty(n, dtype=np.int64)
        to_csr[a.data.astype(np.int64) - 1] = np.arange(n)
        r_u = np.repeat(np.arange(ndof), np.diff(a.indptr))
        return r_u, a.indices.astype(np.int64), to_csr
    uniq, to_csr = np.unique(rows * ndof + cols, return_inverse=True)
    return uniq // ndof, uniq % ndof, to_csr


def navier_block(d2: dict, lam, mu, dim: int):
    """``[nI, dim(c), K, dim(e)]`` Navier coefficients of the interior rows (module docstring):
    ``mu delta_ce (sum_d D_dd) + (lam + mu) D_ce`` from the second-derivative weights ``d2``."""
    lap = sum(d2[second_name(c, c)] for c in range(dim))
    return jnp.stack(
        [
            jnp.stack(
                [
                    (lam + mu) * d2[second_name(c, e)] + (mu * lap if c == e else 0.0)
                    for e in range(dim)
                ],
                axis=-1,
            )
            for c in range(dim)
        ],
        axis=1,
    )


BLOCKS = ("navier", "traction", "value")


def value_blocks(
    pattern: Pattern, plan: RowPlan, d2: dict, d1: dict, lam, mu, dim: int, kinds=BLOCKS
) -> dict:
    """K's values as dense blocks with their padding (JAX, traceable): ``"navier"``
    ``[nI, dim(c), K, dim(e)]``, ``"traction"`` ``[nT, K, dim(e)]`` and ``"value"``
    ``[nV, dim(e)]``, those of ``kinds`` that the row plan has, in that order. A padded entry
    is 0 (its weight is), so a block row's largest magnitude is its CSR row's."""
    out = {}
    if len(plan.interior) and "navier" in kinds:
        out["navier"] = navier_block(d2, lam, mu, dim)
    if len(plan.t_particle) and "traction" in kinds:
        beta = jnp.asarray(plan.t_beta)
        nrm = jnp.asarray(plan.t_normal)
        eye = jnp.eye(dim)
        bn = jnp.sum(beta * nrm, axis=1)
        C = (
            lam * bn[:, None, None] * eye
            + mu * beta[:, :, None] * nrm[:, None, :]
            + mu * nrm[:, :, None] * beta[:, None, :]
        )  # [nT, e, b]
        D1 = jnp.stack([d1[a] for a in first_names(dim)], axis=-1)[pattern.t_unique]  # [nT,K,b]
        out["traction"] = jnp.einsum("tkb,teb->tke", D1, C)
    if len(plan.v_particle) and "value" in kinds:
        out["value"] = jnp.asarray(plan.v_alpha) * jnp.ones((), jnp.result_type(lam))
    return out


def boundary_sources(pattern: Pattern, plan: RowPlan, dim: int, K: int, positions):
    """Where the CSR entries at ``positions`` (numpy) come from in the traction and value
    blocks laid end to end (as ``value_blocks(..., kinds=("traction", "value"))`` gives them),
    on the direct path (``K``: the neighbour table's width); None on the general one. The
    entries must lie in traction or value rows, so their values need no Navier block."""
    if pattern.from_blocks is None:
        return None
    src = pattern.from_blocks[positions].astype(np.int64) - len(plan.interior) * dim * K * dim
    if len(src) and src.min() < 0:
        raise RuntimeError("internal: a boundary entry comes from a Navier block")
    return src


def _csr_data(pattern: Pattern, blocks: dict):
    if pattern.from_blocks is not None:
        # one gather: cheaper on the CPU than XLA's scatter-add of the same entries
        coo = jnp.concatenate([b.reshape(-1) for b in blocks.values()])
        return coo[jnp.asarray(pattern.from_blocks)]
    keep = {"navier": pattern.n_keep, "traction": pattern.t_keep}
    coo = jnp.concatenate(
        [b.reshape(-1)[keep[k]] if k in keep else b.reshape(-1) for k, b in blocks.items()]
    )
    return jax.ops.segment_sum(coo, jnp.asarray(pattern.to_csr), num_segments=pattern.nnz)


def matrix_values(pattern: Pattern, plan: RowPlan, d2: dict, d1: dict, lam, mu, dim: int):
    """CSR data of K (JAX, traceable).

    Args:
        pattern: from :func:`build_pattern`.
        plan: the row plan.
        d2: second-derivative weights ``{name: [nI, K]}`` at the interior particles.
        d1: first-derivative weights ``{name: [nU, K]}`` at ``plan.traction_particles``.
        lam, mu: Lamé parameters (scalars, may be traced).
        dim: spatial dimension.

    Returns:
        ``[nnz]`` CSR data.
    """
    return _csr_data(pattern, value_blocks(pattern, plan, d2, d1, lam, mu, dim))


def equilibrated_values(pattern: Pattern, plan: RowPlan, d2: dict, d1: dict, lam, mu, dim: int):
    """``(data * scale[rows], scale)``: K's CSR data with each row multiplied by ``scale``
    (``[N dim]``), the reciprocal of the row's largest magnitude, held out of
    differentiation. The arguments are :func:`matrix_values`'s.

    On the direct path the scale comes from the blocks (``Pattern.row_source``) and the
    blocks are scaled before their gather: no nnz-long row index, no scatter-max over every
    entry. Both paths multiply by the reciprocal (XLA would turn the blocks' division by a
    broadcast row maximum into that product anyway), so they give the same values.
    """
    blocks = value_blocks(pattern, plan, d2, d1, lam, mu, dim)
    if pattern.from_blocks is None:
        data = _csr_data(pattern, blocks)
        rows = jnp.asarray(pattern.row_ids)
        peak = jax.ops.segment_max(jnp.abs(data), rows, pattern.shape[0])
        scale = jax.lax.stop_gradient(1.0 / peak)
        return data * scale[rows], scale
    axes = {"navier": (2, 3), "traction": (1, 2), "value": (1,)}
    scale = {
        k: jax.lax.stop_gradient(1.0 / jnp.max(jnp.abs(b), axis=axes[k])) for k, b in blocks.items()
    }
    scaled = {k: b * jnp.expand_dims(scale[k], axes[k]) for k, b in blocks.items()}
    rows = jnp.concatenate([m.reshape(-1) for m in scale.values()])
    return _csr_data(pattern, scaled), rows[jnp.asarray(pattern.row_source)]


def matvec(pattern: Pattern, data, x):
    """``K x`` in JAX for CSR ``data``; ``x`` is ``[ndof]`` or ``[ndof, b]``."""
    gathered = x[jnp.asarray(pattern.indices)]
    prod = data[:, None] * gathered if x.ndim == 2 else data * gathered
    n = pattern.shape[0]
    if pattern._row_ids is not None:
        rows = jnp.asarray(pattern._row_ids)
    else:  # made here from indptr (traced where the caller passes it), not kept
        counts = jnp.diff(jnp.asarray(pattern.indptr))
        rows = jnp.repeat(jnp.arange(n, dtype=counts.dtype), counts, total_repeat_length=len(data))
    return jax.ops.segment_sum(prod, rows, num_segments=n, indices_are_sorted=True)
