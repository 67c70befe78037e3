"""Particle partition for sharded dynamics: recursive coordinate bisection and halo tables.

The condensed leapfrog (``_condense.py``) touches, per interior particle, its neighbours'
displacements (the Navier blocks), and per boundary dof, interior displacements (K_BI) and
other boundary dofs (K_BB). A shard owns a block of particles, interior and boundary; every
value it reads from another block arrives through a halo. The exchange is organised in rounds
of a cyclic shift k: shard q sends to shard (q + k) mod P the values that shard needs, packed
into a table padded to the longest list of that round (one ``ppermute`` per round, only the
rounds with traffic). Bisection keeps blocks compact, so the halo is a thin layer and most
rounds are empty.

Every table is a numpy array with a leading ``[P]`` axis, put on the mesh as a sharded
argument of the jitted step: closing over an array that spans other processes' devices is an
error under ``jax.distributed``.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from ._condense import blocks
from ._solve import as_discretization

__all__ = ["Sharded", "shard", "rcb_partition"]

# Bisection weight of a boundary particle relative to an interior one: a boundary particle
# costs a K_BI row and its recovery, far less than a Navier row's W-neighbour contraction.
BOUNDARY_WEIGHT = 0.25


def rcb_partition(points, parts: int, weights=None) -> np.ndarray:
    """``[N]`` block of each point: recursive coordinate bisection into ``parts`` blocks.

    Each cut is across the longest extent of the current block, at the weighted quantile that
    gives the two halves work in proportion to their number of blocks, so any ``parts`` (not
    only powers of two) gets blocks of about equal weight.
    """
    x = np.asarray(points, float)
    w = np.ones(len(x)) if weights is None else np.asarray(weights, float)
    owner = np.zeros(len(x), np.int64)

    def split(idx, n, base):
        if n == 1:
            owner[idx] = base
            return
        ax = int(np.argmax(np.ptp(x[idx], axis=0)))
        order = idx[np.argsort(x[idx, ax], kind="stable")]
        left = n // 2
        cum = np.cumsum(w[order])
        cut = int(np.searchsorted(cum, cum[-1] * left / n))
        cut = min(max(cut, left), len(order) - (n - left))  # every block gets a point
        split(order[:cut], left, base)
        split(order[cut:], n - left, base + left)

    split(np.arange(len(x)), int(parts), 0)
    return owner


@dataclasses.dataclass(frozen=True, eq=False)
class Sharded:
    """A discretisation partitioned over the particle axis of a mesh (:func:`shard`).

    Shapes use ``P`` (shards), ``nI`` / ``nB`` (the largest count of interior / boundary
    particles on one shard; shorter blocks are padded), ``HI`` / ``HB`` (halo slots of
    interior / boundary particles), ``W`` (Navier slots) and ``WB`` (K_BI slots).

    Attributes:
        disc: the discretisation.
        mesh: the mesh; ``axis`` is its one axis name.
        owner: ``[N]`` shard of each particle.
        n_interior, n_boundary: ``[P]`` real interior / boundary particles per shard.
        tables: numpy index tables, each ``[P, ...]``:
            ``I_rows [P, nI]`` / ``B_rows [P, nB]``: interior-particle row / boundary-particle
            row (in ``Blocks`` order) of each slot (0 on padding);
            ``I_valid``, ``B_valid``: slot holds a real particle;
            ``nav [P, nI, W]``: each Navier slot's position in the shard's extended rows
            ``[own interior (nI), own boundary (nB), halo interior (HI), halo boundary (HB)]``;
            ``BI [P, nB dim, WB]``: each K_BI slot's dof in ``[own interior, halo interior]``;
            ``sendI{k}`` / ``sendB{k}`` ``[P, M_k]``: own slots sent in round k.
        rounds_I, rounds_B: the shifts k with traffic, in exchange order.
        halo_I, halo_B: ``[P]`` distinct off-block particles each shard receives.
    """

    disc: object
    mesh: Mesh
    axis: str
    owner: np.ndarray
    n_interior: np.ndarray
    n_boundary: np.ndarray
    tables: dict
    rounds_I: tuple
    rounds_B: tuple
    halo_I: np.ndarray
    halo_B: np.ndarray

    @property
    def P(self) -> int:
        return len(self.n_interior)

    @property
    def nI(self) -> int:
        return self.tables["I_rows"].shape[1]

    @property
    def nB(self) -> int:
        return self.tables["B_rows"].shape[1]

    def halo_bytes(self, itemsize: int = 8) -> dict:
        """Bytes one exchange of a displacement field moves: exact (distinct values) and as
        sent (padded tables), per shard and per step-round."""
        dim = self.disc.dim
        sent = sum(self.tables[f"sendI{k}"].shape[1] for k in self.rounds_I)
        sent += sum(self.tables[f"sendB{k}"].shape[1] for k in self.rounds_B)
        return {
            "exact_per_shard": ((self.halo_I + self.halo_B) * dim * itemsize).tolist(),
            "padded_per_shard": sent * dim * itemsize,
        }

    def put(self, arrays: dict) -> dict:
        """numpy ``[P, ...]`` arrays -> global arrays sharded over the mesh's axis (each
        process materialises only its own devices' blocks)."""
        spec = NamedSharding(self.mesh, P(self.axis))
        return {
            k: jax.make_array_from_callback(v.shape, spec, lambda i, v=v: v[i])
            for k, v in arrays.items()
        }

    def replicate(self, tree):
        """A pytree of numpy arrays -> global arrays replicated on every device of the mesh."""
        spec = NamedSharding(self.mesh, P())

        def put(v):
            v = np.asarray(v)
            return jax.make_array_from_callback(v.shape, spec, lambda i: v[i])

        return jax.tree_util.tree_map(put, tree)


def shard(problem_or_disc, mesh: Mesh, owner=None) -> Sharded:
    """Partition a discretisation over a one-axis ``jax.sharding.Mesh`` (host-only).

    Args:
        problem_or_disc: a problem or discretisation.
        mesh: a mesh with exactly one axis (the particle axis); ``P = mesh.size`` shards, in
            the mesh's device order (processes included under ``jax.distributed``).
        owner: optional ``[N]`` int block of each particle in ``[0, P)``; None takes recursive
            coordinate bisection of the particles, interior ones weighted 1 and boundary ones
            ``BOUNDARY_WEIGHT``. Blocks may have any sizes (shorter ones are padded), but each
            must own at least one particle.

    Returns:
        :class:`Sharded`, which :func:`simulate_sharded` accepts in place of the discretisation.
    """
    disc = as_discretization(problem_or_disc)
    if not isinstance(mesh, Mesh):
        raise ValueError(
            f"shard: `mesh` is a {type(mesh).__name__}; pass a "
            f"jax.sharding.Mesh(devices, ('particles',)) with one axis."
        )
    if len(mesh.axis_names) != 1:
        raise ValueError(
            f"shard: `mesh` has axes {mesh.axis_names}; the particle partition "
            f"needs a mesh with exactly one axis, e.g. Mesh(jax.devices(), ('p',))."
        )
    axis = mesh.axis_names[0]
    n_parts = int(mesh.devices.size)
    s, dim = disc.structure, disc.dim
    bl = blocks(s)
    n = s.n
    interior = s.plan.interior
    bparts = np.setdiff1d(np.arange(n), interior)
    is_int = np.zeros(n, bool)
    is_int[interior] = True
    if owner is None:
        owner = rcb_partition(
            np.asarray(disc.problem.cloud.points), n_parts, np.where(is_int, 1.0, BOUNDARY_WEIGHT)
        )
    else:
        owner = np.asarray(owner)
        if owner.shape != (n,) or not np.issubdtype(owner.dtype, np.integer):
            raise ValueError(
                f"shard: `owner` has shape {owner.shape} and dtype {owner.dtype}; "
                f"expected an int array of shape ({n},)."
            )
        if owner.min() < 0 or owner.max() >= n_parts:
            raise ValueError(
                f"shard: `owner` values lie in [{owner.min()}, {owner.max()}]; "
                f"use blocks 0..{n_parts - 1} for a mesh of {n_parts} devices."
            )
        owner = owner.astype(np.int64)
    empty = np.setdiff1d(np.arange(n_parts), owner)
    if empty.size:
        raise ValueError(
            f"shard: block(s) {empty.tolist()} own no particle; use fewer devices "
            f"or a different `owner`."
        )

    # rows of concatenate([s_I, s_B]).reshape(-1, dim): interior particles, then boundary ones
    nIp = len(interior)
    row_of = np.empty(n, np.int64)
    row_of[interior] = np.arange(nIp)
    row_of[bparts] = nIp + np.arange(len(bparts))
    part_of_row = np.concatenate([interior, bparts])
    I_s = [interior[owner[interior] == q] for q in range(n_parts)]
    B_s = [bparts[owner[bparts] == q] for q in range(n_parts)]
    nI_max = max(max(len(a) for a in I_s), 1)
    nB_max = max(max(len(a) for a in B_s), 1)
    slot = np.empty(n, np.int64)  # a particle's slot on its own shard
    for q in range(n_parts):
        slot[I_s[q]] = np.arange(len(I_s[q]))
        slot[B_s[q]] = np.arange(len(B_s[q]))

    nav_parts = part_of_row[bl.nav_idx]  # [nIp, W] neighbour particles of each interior one
    bi_pos, bi_col = bl.ell["BI"]  # [nB dofs, WB]; col = interior dof
    bi_real = bi_pos < len(bl.pos["BI"])
    bi_parts = interior[bi_col // dim]
    b_index = np.searchsorted(bparts, np.arange(n))  # boundary particle -> its row in bparts

    need_I, need_B = [], []
    for q in range(n_parts):
        nb = nav_parts[row_of[I_s[q]]][bl.nav_valid[row_of[I_s[q]]]]
        dofs = (b_index[B_s[q]][:, None] * dim + np.arange(dim)).ravel()
        bi = bi_parts[dofs][bi_real[dofs]]
        cand = np.concatenate([nb, bi])
        off = np.unique(cand[owner[cand] != q])
        need_I.append(off[is_int[off]])
        need_B.append(off[~is_int[off]])

    tables, rounds = {}, {}
    halo_pos = [dict() for _ in range(n_parts)]  # per shard: particle -> position in its halo
    for kind, need in (("I", need_I), ("B", need_B)):
        shifts, start = [], [0] * n_parts
        for k in range(1, n_parts):
            lists = [need[r][owner[need[r]] == (r - k) % n_parts] for r in range(n_parts)]
            M = max(len(v) for v in lists)
            if M == 0:
                continue
            shifts.append(k)
            send = np.zeros((n_parts, M), np.int32)
            for r, v in enumerate(lists):
                send[(r - k) % n_parts, : len(v)] = slot[v]
                for j, p in enumerate(v):
                    halo_pos[r][p] = (kind, start[r] + j)
                start[r] += M
            tables[f"send{kind}{k}"] = send
        rounds[kind] = tuple(shifts)
        if kind == "I":
            HI = start[0] if n_parts else 0

    nav_w = bl.nav_idx.shape[1]
    wb = bi_col.shape[1]
    I_rows = np.zeros((n_parts, nI_max), np.int64)
    B_rows = np.zeros((n_parts, nB_max), np.int64)
    I_valid = np.zeros((n_parts, nI_max), bool)
    B_valid = np.zeros((n_parts, nB_max), bool)
    nav = np.zeros((n_parts, nI_max, nav_w), np.int32)
    BI = np.zeros((n_parts, nB_max * dim, wb), np.int32)
    for q in range(n_parts):
        ext = np.full(n, -1, np.int64)  # position in [own I, own B, halo I, halo B]
        extI = np.full(n, -1, np.int64)  # position in [own I, halo I]
        ext[I_s[q]] = extI[I_s[q]] = slot[I_s[q]]
        ext[B_s[q]] = nI_max + slot[B_s[q]]
        for p, (kind, j) in halo_pos[q].items():
            if kind == "I":
                ext[p] = nI_max + nB_max + j
                extI[p] = nI_max + j
            else:
                ext[p] = nI_max + nB_max + HI + j
        ni, nb = len(I_s[q]), len(B_s[q])
        I_rows[q, :ni], I_valid[q, :ni] = row_of[I_s[q]], True
        B_rows[q, :nb], B_valid[q, :nb] = b_index[B_s[q]], True
        rows = row_of[I_s[q]]
        pos = np.where(bl.nav_valid[rows], ext[nav_parts[rows]], 0)
        if np.any(pos < 0):
            raise RuntimeError("internal: a Navier neighbour has no halo slot")
        nav[q, :ni] = pos
        dofs = (b_index[B_s[q]][:, None] * dim + np.arange(dim)).ravel()
        cols = extI[bi_parts[dofs]] * dim + bi_col[dofs] % dim
        cols = np.where(bi_real[dofs], cols, 0)
        if np.any(cols < 0):
            raise RuntimeError("internal: a K_BI column has no halo slot")
        BI[q, : len(dofs)] = cols
    tables.update(I_rows=I_rows, B_rows=B_rows, I_valid=I_valid, B_valid=B_valid, nav=nav, BI=BI)
    count = lambda lists: np.array([len(a) for a in lists])
    return Sharded(
        disc,
        mesh,
        axis,
        owner,
        count(I_s),
        count(B_s),
        tables,
        rounds["I"],
        rounds["B"],
        count(need_I),
        count(need_B),
    )
