"""GMRES preconditioned by pyamg's nonsymmetric smoothed aggregation (optional: pyamg)."""

from __future__ import annotations

import numpy as np

from ._krylov import KrylovFactor

__all__ = ["AmgFactor", "available"]


def available() -> bool:
    try:
        import pyamg  # noqa: F401
    except ImportError:
        return False
    return True


def _hierarchy(A, dim):
    import pyamg

    # Near-null space: the dim translations (interleaved dofs), the rigid modes of elasticity
    # that survive collocation's value rows best, aggregated by particle blocks.
    n = A.shape[0]
    B = np.kron(np.ones((n // dim, 1)), np.eye(dim)) if n % dim == 0 else None
    return pyamg.smoothed_aggregation_solver(
        A.tocsr(),
        B=B,
        symmetry="nonsymmetric",
        strength="evolution",
        max_coarse=500,
    )


class AmgFactor(KrylovFactor):
    """The hierarchy of ``A^T`` (for adjoint solves) is built on the first transposed solve."""

    name = "amg"

    def __init__(self, A, dim=2, rtol=1e-12, restart=200, maxiter=50):
        super().__init__(A, rtol, restart, maxiter)
        if not available():
            raise ImportError("solver='amg' needs pyamg: pip install pyamg")
        self.dim = dim
        self._ml = {False: _hierarchy(self.A, dim)}
        self._M = {}
        self.nbytes = self._bytes()
        ops = sum(lv.A.nnz for lv in self._ml[False].levels)
        self.fill = ops / max(self.A.nnz, 1)

    def _bytes(self):
        total = 12 * self.A.nnz
        for ml in self._ml.values():
            for lv in ml.levels:
                for name in ("A", "P", "R"):
                    M = getattr(lv, name, None)
                    if M is not None and hasattr(M, "nnz"):
                        total += 12 * M.nnz
        return total

    def precondition(self, v, transpose):
        if transpose not in self._ml:
            self._ml[transpose] = _hierarchy(self.A.T.tocsr(), self.dim)
            self.nbytes = self._bytes()
        if transpose not in self._M:
            self._M[transpose] = self._ml[transpose].aspreconditioner(cycle="V")
        return self._M[transpose].matvec(v)

    def close(self) -> None:
        self._ml, self._M = {}, {}
