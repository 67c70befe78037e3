"""GMRES preconditioned by SuperLU's incomplete LU (``scipy.sparse.linalg.spilu``)."""

from __future__ import annotations

import scipy.sparse.linalg as spla

from ._krylov import KrylovFactor
from ._superlu import FACTOR_BYTES_PER_ENTRY

__all__ = ["IluGmresFactor"]


class IluGmresFactor(KrylovFactor):
    name = "ilu_gmres"

    def __init__(self, A, rtol=1e-12, restart=200, maxiter=50, drop_tol=1e-5, fill_factor=20):
        super().__init__(A, rtol, restart, maxiter)
        self._ilu = spla.spilu(self.A.tocsc(), drop_tol=drop_tol, fill_factor=fill_factor)
        nnz = self._ilu.L.nnz + self._ilu.U.nnz
        self.nbytes = FACTOR_BYTES_PER_ENTRY * nnz + 12 * self.A.nnz
        self.fill = nnz / max(self.A.nnz, 1)

    def precondition(self, v, transpose):
        return self._ilu.solve(v, trans="T" if transpose else "N")

    def close(self) -> None:
        self._ilu = None
