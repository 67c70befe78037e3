"""SuperLU (``scipy.sparse.linalg.splu``): the direct solver that always installs."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

__all__ = ["SuperLUFactor", "splu", "FACTOR_BYTES_PER_ENTRY"]

# Resident bytes per L + U entry of a SuperLU factor: the process grew by 1.6-1.9x the 12 B of
# a float64 value and an int32 index (Kirsch k = 21 at 32k direct: 0.92 GB for 0.48 GB counted
# that way; Lame k = 60 at 3.3k direct 0.54 / 0.30 GB, at 10k block Jacobi 0.54 / 0.34 GB).
FACTOR_BYTES_PER_ENTRY = 24
SPLU_CHECK_RTOL = 1e-10  # largest backward error of the fast ordering (splu)
ROW_SPREAD_MAX = 10.0  # largest row-maximum ratio for that ordering; else COLAMD (splu)


def backward_error(A, x, b, r=None, norm_A=None) -> float:
    """Normwise backward error ``|Ax - b| / (|A| |x| + |b|)`` (infinity norms), the worst
    column's for ``[n, r]`` right-hand sides; ``r``: the residual ``b - Ax`` and ``norm_A``:
    ``|A|``, where the caller has them. A zero ``b`` solved by a zero ``x`` has error 0."""
    norm_A = spla.norm(A, np.inf) if norm_A is None else norm_A
    r = b - A @ x if r is None else r
    scale = norm_A * np.abs(x).max(axis=0) + np.abs(b).max(axis=0)
    return float(np.max(np.abs(r).max(axis=0) / np.maximum(scale, np.finfo(float).tiny)))


def splu(A: sp.csr_matrix):
    """SuperLU with a minimum-degree ordering of A + A^T and diagonal-preferring pivoting.

    MFPM's pattern is nearly symmetric (neighbour relations mostly are: 95-97 % on Kirsch),
    and this ordering fills less than the column ordering COLAMD: Kirsch k = 21, N = 16k and
    64k: fill 12.3x / 18.0x against 18.5x / 29.1x, factorisation 1.8x / 2.1x faster (Lame
    k = 60, N = 3.3k: 1.2x faster). Pivoting only below 0.1 of the column maximum can be less
    stable, so the factor is checked on a random right-hand side and redone with COLAMD and
    partial pivoting if its normwise backward error is above ``SPLU_CHECK_RTOL``.

    Diagonal pivoting needs comparable rows: on the raw Kirsch matrix (value rows ~1, Navier
    rows ~E/h^2) it departed from the ordering and took 47 s against COLAMD's 3.1 s at
    N = 16k (fill 75x). The callers pass row-equilibrated matrices (solve_static and the
    K_BB of the dynamics); a matrix whose row maxima spread by more than ``ROW_SPREAD_MAX``
    goes straight to COLAMD. Figures: ``python benchmarks/probes.py splu_ordering``.
    """
    Ac = A.tocsc()
    row_max = abs(A).max(axis=1).toarray().ravel()
    if not row_max.max() <= ROW_SPREAD_MAX * row_max.min():
        return spla.splu(Ac, permc_spec="COLAMD")
    fac = spla.splu(
        Ac, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.1, options={"SymmetricMode": True}
    )
    b = np.random.default_rng(0).standard_normal(A.shape[0])
    if not backward_error(A, fac.solve(b), b) <= SPLU_CHECK_RTOL:
        del fac
        fac = spla.splu(Ac, permc_spec="COLAMD")
    return fac


class SuperLUFactor:
    """SuperLU factor of a CSR matrix.

    Raises:
        numpy.linalg.LinAlgError: the matrix is exactly singular.
    """

    name = "superlu"

    def __init__(self, A: sp.csr_matrix, ordering=None):
        try:
            self._lu = splu(A)
        except RuntimeError as err:  # "Factor is exactly singular"
            raise np.linalg.LinAlgError(f"SuperLU: the matrix is singular ({err})") from err
        nnz = self._lu.L.nnz + self._lu.U.nnz
        self.nbytes = FACTOR_BYTES_PER_ENTRY * nnz
        self.fill = nnz / max(A.nnz, 1)

    def solve(self, b, transpose: bool = False) -> np.ndarray:
        return self._lu.solve(np.asarray(b, np.float64), trans="T" if transpose else "N")

    def close(self) -> None:
        self._lu = None
