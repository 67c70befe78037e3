"""GMRES preconditioned by exact factors of the diagonal blocks of particle groups.

Non-overlapping Schwarz: the groups come from recursive coordinate bisection (:func:`bisect`),
compact and near-cubic, so a block couples a group's particles with each other and drops the
coupling across group faces. Each block is factorised by the direct solver passed in (PARDISO
where it loads, else SuperLU).

The blocks alone cannot move one group against another, so the error's smoothest part, a
displacement nearly constant over each group, decays slowly, and more slowly with more groups.
A coarse space corrects it: ``Z`` holds one column per group and displacement component, the
constant translation of that group (Nicolaides' coarse space), and the preconditioner is the
two-level multiplicative one,

    x_c = Z (Zᵀ A Z)⁻¹ Zᵀ v,    M⁻¹ v = x_c + B⁻¹ (v - A x_c),

with ``B`` the block diagonal. ``Zᵀ A Z`` is dense and small (groups × dim). Translations
alone: group rotations and linear fields as further coarse columns make GMRES slower on the
Lamé matrices (benchmarks/README.md, "Two-level block Jacobi").

The blocks need not be exact in float64: a preconditioner only steers GMRES, which itself works
in float64 and converges to the same tolerance. Float32 block factors (PARDISO's, unrefined)
are faster to make and smaller than float64 ones, and the solve then runs flexible GMRES
(``_krylov.py``), which takes as many iterations (benchmarks/README.md, "Float32 block
factors").
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from ._krylov import KrylovFactor

__all__ = ["BlockJacobiFactor", "bisect", "coarse_space", "groups_of"]


def bisect(points, idx, size):
    """Recursive coordinate bisection of particles ``idx`` into groups of about ``size``:
    each cut halves the group count across the widest extent (compact, near-cubic groups)."""
    parts = -(-len(idx) // size)
    if parts <= 1:
        return [np.sort(idx)]
    x = points[idx]
    order = idx[np.argsort(x[:, np.argmax(np.ptp(x, axis=0))], kind="stable")]
    cut = len(order) * (parts // 2) // parts
    return bisect(points, order[:cut], size) + bisect(points, order[cut:], size)


def groups_of(points, n: int, dim: int, size: int):
    """Dof groups (a particle's dofs kept together) of about ``size`` particles each."""
    if points is None:
        points = np.arange(n, dtype=np.float64)[:, None]
    points = np.asarray(points, np.float64).reshape(n, -1)
    return [(g[:, None] * dim + np.arange(dim)).ravel() for g in bisect(points, np.arange(n), size)]


def coarse_space(groups, ndof: int, dim: int) -> sp.csr_matrix:
    """``[ndof, len(groups) * dim]``: each group's constant translation along each axis.

    A group's dofs interleave their components (dof = particle * dim + component), as
    :func:`groups_of` keeps them.
    """
    rows = np.concatenate(groups)
    cols = np.concatenate([i * dim + np.asarray(g) % dim for i, g in enumerate(groups)])
    return sp.csr_matrix(
        (np.ones(len(rows)), (rows, cols)), shape=(ndof, len(groups) * dim), dtype=np.float64
    )


class BlockJacobiFactor(KrylovFactor):
    """Two-level block-Jacobi preconditioner (module docstring) around restarted GMRES.

    Args:
        A: the matrix (CSR).
        groups: dof index arrays, one per block.
        block_factor: makes a factor (``solve(b, transpose)``, ``close()``) of a block, on
            the calling thread: of every block, or of those ``try_factor`` left.
        dim: displacement components per particle, for the coarse space.
        coarse: add the coarse correction (False: the blocks alone). It is dropped, and
            ``coarse_dropped`` says why, where ``Zᵀ A Z`` is numerically singular.
        rtol, restart, maxiter: GMRES settings.
        try_factor: ``try_factor(i, Ab)``, a thread-safe factor of block ``i`` or None, which
            leaves that block to ``block_factor``; tried first, on every block.
        pool: an executor that runs ``try_factor`` and the block solves side by side (None:
            one after another); its factors' solves must release the GIL to gain from it.
    """

    name = "block_jacobi"

    def __init__(
        self,
        A,
        groups,
        block_factor,
        dim=1,
        coarse=True,
        rtol=1e-12,
        restart=200,
        maxiter=50,
        *,
        try_factor=None,
        pool=None,
    ):
        super().__init__(A, rtol, restart, maxiter)
        self.blocks = []
        self.pool = pool
        self.Z = self._coarse = None
        self.coarse_dropped = ""
        tried = []
        try:
            if try_factor is not None:
                # the pool submits every block at once; the serial map cuts them out one by one
                subs = (self.A[g][:, g] for g in groups)
                run = map if pool is None else pool.map
                # a factor made but not returned (another block raised) is freed by its __del__
                tried = list(run(try_factor, range(len(groups)), subs))
            for i, g in enumerate(groups):
                f = tried[i] if tried else None
                if tried:
                    tried[i] = None  # self.blocks owns it from here
                try:
                    self.blocks.append((g, block_factor(self.A[g][:, g]) if f is None else f))
                except np.linalg.LinAlgError as err:
                    raise np.linalg.LinAlgError(
                        f"a diagonal block of the collocation matrix is singular ({err}); "
                        f"use solver='direct' or 'iterative'."
                    ) from err
        except BaseException:
            for f in tried:
                if f is not None:
                    f.close()
            self.close()
            raise
        if coarse and len(groups) > 1:
            self._set_coarse(coarse_space(groups, self.A.shape[0], dim))
        # a float32 factor's rounding differs from one vector to the next: flexible GMRES
        self.flexible = any(getattr(f, "precision", "") == "single" for _, f in self.blocks)
        self.nbytes = sum(f.nbytes for _, f in self.blocks) + 12 * self.A.nnz
        if self.Z is not None:
            self.nbytes += 8 * self._coarse[0].size + 16 * (self.Z.nnz + self._AZ[False].nnz)
        self.fill = sum(f.fill * len(g) for g, f in self.blocks) / max(self.A.shape[0], 1)

    def _set_coarse(self, Z):
        AZ = (self.A @ Z).tocsr()  # a few nonzeros per row: the groups a row's stencil touches
        Ac = (Z.T @ AZ).toarray()
        # LAPACK's getrf itself, not sla.lu_factor: that warns on a singular Ac, and silencing
        # it would touch the global warning filters from the factor cache's thread. A singular
        # Ac is detected, and reported, below.
        (getrf,) = sla.get_lapack_funcs(("getrf",), (Ac,))
        lu, piv, _ = getrf(Ac)
        d = np.abs(np.diag(lu))
        if not np.all(np.isfinite(lu)) or d.min() <= 1e-13 * d.max():
            self.coarse_dropped = (
                f"the coarse matrix Z^T A Z ({Ac.shape[0]}x{Ac.shape[0]}) is numerically singular"
            )
            return
        self.Z, self.ZT, self._coarse = Z, Z.T.tocsr(), (lu, piv)
        self._AZ = {False: AZ, True: None}

    def _blocks(self, v, transpose):
        z = np.empty_like(v)

        def one(block):
            g, f = block
            z[g] = f.solve(v[g], transpose)

        if self.pool is None:
            for block in self.blocks:
                one(block)
        else:
            for _ in self.pool.map(one, self.blocks):
                pass
        return z

    def _coarse_solve(self, v, transpose):
        return sla.lu_solve(self._coarse, self.ZT @ v, trans=int(transpose))

    def coarse_correction(self, v, transpose=False):
        """``x_c = Z (Zᵀ A Z)⁻¹ Zᵀ v`` (with ``Aᵀ`` where ``transpose``), which leaves the
        residual ``v - A x_c`` orthogonal to every column of ``Z``."""
        return self.Z @ self._coarse_solve(v, transpose)

    def precondition(self, v, transpose):
        if self.Z is None:
            return self._blocks(v, transpose)
        y = self._coarse_solve(v, transpose)
        if self._AZ[transpose] is None:
            self._AZ[transpose] = (self.A.T @ self.Z).tocsr()
        # A x_c = (A Z) y: A Z holds a few nonzeros per row, A itself up to ~170 (3D, k = 60)
        return self.Z @ y + self._blocks(v - self._AZ[transpose] @ y, transpose)

    def close(self) -> None:
        for _, f in self.blocks:
            f.close()
        self.blocks = []
