"""Restarted GMRES around a preconditioner, shared by the iterative factor classes.

A preconditioner applied in float32 (block Jacobi's float32 block factors) is not a fixed
linear map: its rounding differs from one vector to the next. GMRES assumes a fixed one, and
with it its residual estimate runs ahead of the true residual, so it restarts and takes
several times the iterations. Flexible GMRES (pyamg's ``fgmres``, which keeps every
preconditioned vector) takes the same iterations as with float64 blocks
(benchmarks/README.md, "Float32 block factors").
"""

from __future__ import annotations

import numpy as np
import scipy.sparse.linalg as spla

__all__ = ["ConvergenceError", "KrylovFactor"]


class ConvergenceError(RuntimeError):
    """An iterative solve stopped above its tolerance."""


class KrylovFactor:
    """Base of the preconditioned-GMRES "factors": ``A`` kept, ``precondition(v, transpose)``.

    Attributes:
        rtol, restart, maxiter: GMRES relative tolerance, Krylov size and restarts.
        iterations: inner iterations of the latest solve (all columns together).
        flexible: solve with flexible GMRES (module docstring), for a preconditioner that is
            not exactly linear; it keeps a second Krylov basis (``restart`` vectors).
    """

    name = "krylov"
    flexible = False

    def __init__(self, A, rtol=1e-12, restart=200, maxiter=50):
        self.A = A.tocsr()
        self._AT = None
        self.rtol, self.restart, self.maxiter = rtol, restart, maxiter
        self.iterations = 0

    def precondition(self, v, transpose):  # pragma: no cover - abstract
        raise NotImplementedError

    def solve(self, b, transpose: bool = False) -> np.ndarray:
        if transpose and self._AT is None:
            self._AT = self.A.T.tocsr()
        op = self._AT if transpose else self.A
        b64 = np.asarray(b, np.float64)
        M = spla.LinearOperator(
            op.shape, lambda v: self.precondition(v, transpose), dtype=np.float64
        )
        cols = b64.reshape(b64.shape[0], -1)
        out = np.empty_like(cols)
        self.iterations = 0
        for j in range(cols.shape[1]):
            count = [0]

            def step(_, count=count):
                count[0] += 1

            if self.flexible:
                from pyamg.krylov import fgmres

                res = []  # ||r|| before and after each inner iteration
                restart = min(self.restart, op.shape[0])  # pyamg warns for more than n
                kw = {"tol": self.rtol, "restart": restart, "maxiter": self.maxiter}
                x, info = fgmres(op, cols[:, j], M=M, residuals=res, **kw)
                count[0] = len(res) - 1
            else:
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
            self.iterations += count[0]
            if info != 0:
                res = np.linalg.norm(op @ x - cols[:, j]) / max(np.linalg.norm(cols[:, j]), 1e-300)
                raise ConvergenceError(
                    f"GMRES ({self.name}{', transposed' if transpose else ''}) did not converge: "
                    f"{count[0]} iterations (restart {self.restart}, at most {self.maxiter} "
                    f"cycles), relative residual {res:.1e} > rtol {self.rtol:.0e}; use "
                    f"solver='direct', another iterative solver, or a larger k."
                )
            out[:, j] = x
        return out.reshape(b64.shape)

    def close(self) -> None:
        pass
