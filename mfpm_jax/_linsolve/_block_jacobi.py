"""GMRES preconditioned by exact factors of the diagonal blocks of particle groups.

Non-overlapping additive Schwarz: the groups come from recursive coordinate bisection
(:func:`bisect`), compact and near-cubic, so a block couples a group's particles with each
other and drops the coupling across group faces. Each block is factorised by the direct
solver passed in (PARDISO where it loads, else SuperLU).
"""

from __future__ import annotations

import numpy as np

from ._krylov import KrylovFactor

__all__ = ["BlockJacobiFactor", "bisect", "groups_of"]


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


class BlockJacobiFactor(KrylovFactor):
    name = "block_jacobi"

    def __init__(self, A, groups, block_factor, rtol=1e-12, restart=200, maxiter=50):
        super().__init__(A, rtol, restart, maxiter)
        self.blocks = []
        try:
            for g in groups:
                try:
                    self.blocks.append((g, block_factor(self.A[g][:, g])))
                except np.linalg.LinAlgError as err:
                    raise np.linalg.LinAlgError(
                        f"a diagonal block of the collocation matrix is singular ({err}); "
                        f"use solver='direct' or 'iterative'."
                    ) from err
        except BaseException:
            self.close()
            raise
        self.nbytes = sum(f.nbytes for _, f in self.blocks) + 12 * self.A.nnz
        self.fill = sum(f.fill * len(g) for g, f in self.blocks) / max(self.A.shape[0], 1)

    def precondition(self, v, transpose):
        z = np.empty_like(v)
        for g, f in self.blocks:
            z[g] = f.solve(v[g], transpose)
        return z

    def close(self) -> None:
        for _, f in self.blocks:
            f.close()
        self.blocks = []
