"""Row classification: which collocation equation each particle's components carry (host side).

Every particle contributes ``dim`` equations, one per component slot c:

* interior particles: the Navier equation for component c;
* boundary particles: a *value* row ``alpha . s_i = g`` or a *traction* row
  ``beta . (sigma(grad s_i) n) = g``.

A particle in several boundary sets fills its slots in this order of precedence (API.md):

1. Displacement (and the displacement components of Mixed): slot c gets ``e_c . s = sbar_c``;
2. the normal row of Symmetry: ``n . s = 0`` in the free slot with the largest ``|n_c|``;
3. traction rows for the remaining slots: slot c takes its row from the face with the largest
   ``|n_c|``: Traction (``e_c . sigma n = tbar_c``), the traction components of Mixed, or the
   tangential row of Symmetry (``t_c . sigma n = 0`` with t_c the unit projection of e_c onto
   the symmetry plane).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ._checks import head
from ._problem import Displacement, Mixed, Symmetry, Traction

__all__ = ["RowPlan", "classify"]


@dataclasses.dataclass(frozen=True, eq=False)
class RowPlan:
    """Equation layout; every array is numpy. Equation index = particle * dim + slot.

    Attributes:
        interior: ``[nI]`` particles carrying the Navier equations.
        t_particle, t_slot: ``[nT]`` traction rows: particle and component slot.
        t_beta, t_normal: ``[nT, dim]`` row direction and face normal.
        t_src: ``[nT, 2]`` (tag, component) whose value is the right-hand side, tag 0 = zero.
        v_particle, v_slot: ``[nV]`` value rows.
        v_alpha: ``[nV, dim]`` row direction.
        v_src: ``[nV, 2]`` as ``t_src``.
    """

    interior: np.ndarray
    t_particle: np.ndarray
    t_slot: np.ndarray
    t_beta: np.ndarray
    t_normal: np.ndarray
    t_src: np.ndarray
    v_particle: np.ndarray
    v_slot: np.ndarray
    v_alpha: np.ndarray
    v_src: np.ndarray

    @property
    def traction_particles(self) -> np.ndarray:
        """Particles that need first-derivative weights (sorted, unique)."""
        return np.unique(self.t_particle)

    @property
    def couples_boundary_to_interior(self) -> bool:
        """False when every boundary row is a value row (no condensation solve needed)."""
        return len(self.t_particle) > 0


def classify(cloud, bcs: dict) -> RowPlan:
    """Assign one equation to every (particle, component) slot. See the module docstring."""
    n, dim = cloud.points.shape
    tags, normals = cloud.tags, cloud.normals
    boundary = np.flatnonzero(np.any(tags > 0, axis=1))
    interior = np.flatnonzero(~np.any(tags > 0, axis=1))
    T, V = [], []  # (particle, slot, direction, normal, tag, comp)
    eye = np.eye(dim)
    for i in boundary:
        faces = [(int(t), normals[i, s]) for s, t in enumerate(tags[i]) if t > 0]
        slots: list = [None] * dim
        for t, _ in faces:  # 1. displacement components
            bc = bcs[t]
            comps = (
                range(dim)
                if isinstance(bc, Displacement)
                else (bc.displacement if isinstance(bc, Mixed) else ())
            )
            for c in comps:
                if slots[c] is None:
                    slots[c] = ("v", eye[c], None, t, c)
        for t, nrm in faces:  # 2. symmetry normal rows
            if isinstance(bcs[t], Symmetry):
                free = [c for c in range(dim) if slots[c] is None]
                if free:
                    c = max(free, key=lambda c: abs(nrm[c]))
                    if abs(nrm[c]) > 1e-8:
                        slots[c] = ("v", nrm, None, 0, 0)
        for c in range(dim):  # 3. traction rows, face with the largest |n_c|
            if slots[c] is not None:
                continue
            best = None
            for t, nrm in faces:
                bc = bcs[t]
                if isinstance(bc, Traction):
                    cand = ("t", eye[c], nrm, t, c)
                elif isinstance(bc, Mixed) and c in bc.traction:
                    cand = ("t", eye[c], nrm, t, c)
                elif isinstance(bc, Symmetry):
                    tan = eye[c] - np.dot(eye[c], nrm) * nrm
                    if np.linalg.norm(tan) < 1e-8:
                        continue
                    cand = ("t", tan / np.linalg.norm(tan), nrm, 0, 0)
                else:
                    continue
                if best is None or abs(nrm[c]) > abs(best[2][c]) + 1e-12:
                    best = cand
            if best is None:
                raise ValueError(
                    f"bcs: boundary particle {int(i)} (tags {[t for t, _ in faces]}) has no "
                    f"condition for component {c}; give that component a displacement or "
                    f"traction (for Mixed, name every component)."
                )
            slots[c] = best
        for c, (kind, direction, nrm, t, comp) in enumerate(slots):
            row = (int(i), c, np.asarray(direction, float), nrm, t, comp)
            (V if kind == "v" else T).append(row)
    # Value rows must be independent at each particle (e.g. two symmetry planes).
    _check_value_rows(V, dim)

    def pack(rows, with_normal):
        if not rows:
            z = np.zeros((0,), np.int64)
            zz = np.zeros((0, dim))
            return (
                (z, z, zz, zz, np.zeros((0, 2), np.int64))
                if with_normal
                else (z, z, zz, np.zeros((0, 2), np.int64))
            )
        p = np.array([r[0] for r in rows], np.int64)
        s = np.array([r[1] for r in rows], np.int64)
        d = np.array([r[2] for r in rows], float)
        src = np.array([(r[4], r[5]) for r in rows], np.int64)
        if with_normal:
            return p, s, d, np.array([r[3] for r in rows], float), src
        return p, s, d, src

    tp, ts, tb, tn, tsrc = pack(T, True)
    vp, vs, va, vsrc = pack(V, False)
    return RowPlan(interior, tp, ts, tb, tn, tsrc, vp, vs, va, vsrc)


def _check_value_rows(V, dim):
    # Singular values of each particle's value-row directions, one batched SVD per row count
    # (as np.linalg.matrix_rank with tol 1e-8: a rank below the count is a dependent row).
    p = np.array([r[0] for r in V], np.int64)
    d = np.array([r[2] for r in V], float).reshape(len(V), dim)
    order = np.argsort(p, kind="stable")
    p, d = p[order], d[order]
    first, counts = np.unique(p, return_index=True, return_counts=True)[1:]
    dependent = np.zeros(len(first), bool)
    for m in np.unique(counts):
        sel = np.flatnonzero(counts == m)
        rows = d[first[sel, None] + np.arange(m)]  # [G, m, dim]
        sv = np.linalg.svd(rows, compute_uv=False)
        dependent[sel] = (sv > 1e-8).sum(axis=1) < m
    bad = p[first[dependent]].tolist()
    if bad:
        raise ValueError(
            f"bcs: particle(s) {head(bad)} get dependent displacement/symmetry rows (e.g. two "
            f"parallel symmetry normals); check their tags and normals."
        )
