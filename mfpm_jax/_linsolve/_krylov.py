"""Restarted GMRES around a preconditioner, shared by the iterative factor classes.

A preconditioner applied in float32 (block Jacobi's float32 block factors) is not a fixed
linear map: its rounding differs from one vector to the next. GMRES assumes a fixed one, and
with it its residual estimate runs ahead of the true residual, so it restarts and takes
several times the iterations. A flexible method keeps every preconditioned vector, so its
update is exact whatever each application was. scipy's GCROT(m, k) (``gcrotmk``) is one: a
flexible GMRES(m) that carries k vectors of the subspace it found over each restart. At Lamé
1e5 GCROT(20, 10) needs about a third of the memory of flexible GMRES(200), which holds two
bases of up to 200 vectors, at 10-20 % more iterations in about the same time
(benchmarks/README.md, "Float32 block factors"); smaller systems, whose vectors are cheap,
get longer cycles.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse.linalg as spla

__all__ = ["ConvergenceError", "KrylovFactor"]

# A flexible solve's vectors: GCROT(m, m / 2) keeps about 3 m of them, so m is what this many
# bytes hold, at least FLEXIBLE_M (and at most ``restart``).
KRYLOV_BYTES = 128 * 2**20
FLEXIBLE_M = 20


class ConvergenceError(RuntimeError):
    """An iterative solve stopped above its tolerance."""


class KrylovFactor:
    """Base of the preconditioned-GMRES "factors": ``A`` kept, ``precondition(v, transpose)``.

    Attributes:
        rtol, restart, maxiter: GMRES relative tolerance, Krylov size and restarts.
        iterations: inner iterations of the latest solve (all columns together).
        krylov: the latest solve's method, ``"GMRES(200)"`` or ``"GCROT(20, 10)"``, say.
        flexible: solve with GCROT(m, k) (module docstring), for a preconditioner that is
            not exactly linear: the m that ``KRYLOV_BYTES`` hold (at least ``FLEXIBLE_M``, at
            most ``restart``) and k = min(m / 2, ``restart`` - m), so a small system runs
            flexible GMRES(``restart``) and a large one GCROT(20, 10); at most
            ``restart * maxiter`` iterations in all, as GMRES.
    """

    name = "krylov"
    flexible = False

    def __init__(self, A, rtol=1e-12, restart=200, maxiter=50):
        self.A = A.tocsr()
        self._AT = None
        self.rtol, self.restart, self.maxiter = rtol, restart, maxiter
        self.iterations = 0
        self.krylov = ""

    def precondition(self, v, transpose):  # pragma: no cover - abstract
        raise NotImplementedError

    def solve(self, b, transpose: bool = False) -> np.ndarray:
        if transpose and self._AT is None:
            self._AT = self.A.T.tocsr()
        op = self._AT if transpose else self.A
        b64 = np.asarray(b, np.float64)
        cols = b64.reshape(b64.shape[0], -1)
        out = np.empty_like(cols)
        self.iterations = 0
        for j in range(cols.shape[1]):
            # inner iterations: GMRES's residual callbacks, GCROT's preconditioner applications
            count = [0]

            def counted(v, count=count):
                count[0] += 1
                return self.precondition(v, transpose)

            def step(_, count=count):
                count[0] += 1

            if self.flexible:
                M = spla.LinearOperator(op.shape, counted, dtype=np.float64)
                fit = KRYLOV_BYTES // (3 * 8 * max(op.shape[0], 1))
                m = min(self.restart, max(FLEXIBLE_M, fit))
                k = min(m // 2, self.restart - m)
                cycles = max(1, self.restart * self.maxiter // m)
                try:
                    x, info = spla.gcrotmk(
                        op, cols[:, j], M=M, rtol=self.rtol, atol=0.0, m=m, k=k, maxiter=cycles
                    )
                except np.linalg.LinAlgError:  # NaN in the Arnoldi process
                    x, info = np.full(op.shape[0], np.nan), -1
                self.krylov = f"GCROT({m}, {k})"
                how = f"flexible {self.krylov}, at most {cycles} cycles"
            else:
                M = spla.LinearOperator(
                    op.shape, lambda v: self.precondition(v, transpose), dtype=np.float64
                )
                x, info = spla.gmres(
                    op,
                    cols[:, j],
                    M=M,
                    rtol=self.rtol,
                    atol=0.0,
                    restart=self.restart,
                    maxiter=self.maxiter,
                    callback=step,
                    callback_type="pr_norm",
                )
                self.krylov = f"GMRES({self.restart})"
                how = f"restart {self.restart}, at most {self.maxiter} cycles"
            self.iterations += count[0]
            if info != 0:
                res = np.linalg.norm(op @ x - cols[:, j]) / max(np.linalg.norm(cols[:, j]), 1e-300)
                raise ConvergenceError(
                    f"GMRES ({self.name}{', transposed' if transpose else ''}) did not converge: "
                    f"{count[0]} iterations ({how}), relative residual {res:.1e} > rtol "
                    f"{self.rtol:.0e}; use solver='direct', another iterative solver, or a "
                    f"larger k."
                )
            out[:, j] = x
        return out.reshape(b64.shape)

    def close(self) -> None:
        pass
