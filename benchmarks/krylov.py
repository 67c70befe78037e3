"""Flexible Krylov methods around block Jacobi's float32 blocks, on a dumped matrix (Linux).

One process factors the matrix once (``HostSolver``, ``solver="block_jacobi"``, float32
PARDISO blocks), then solves ``A x = b`` and ``A^T x = b`` with each variant in turn, with
the peak-RSS mark reset before each solve, so "peak+" is what that solve adds on top of the
matrix and the factor:

    python benchmarks/solvers.py dump lame 100000
    python benchmarks/krylov.py lame-100000 fgmres200,gcrot20_10,gcrot40_20

Variants: ``fgmresM`` is pyamg's flexible GMRES(M) (needs pyamg), ``gcrotM_K`` is scipy's
GCROT(M, K), ``library`` is the factor's own solve. Iterations count the preconditioner's
applications. ``GROUP=800`` in the environment sets the particles per block (default: the
library's).
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np
import scipy.sparse.linalg as spla
import solvers
from memory_phases import _status, reset_peak

from mfpm_jax._linsolve import _block_jacobi, _host


def _solve(variant, op, b, fac, transpose):
    count = [0]

    def precondition(v):
        count[0] += 1
        return fac.precondition(v, transpose)

    M = spla.LinearOperator(op.shape, precondition, dtype=np.float64)
    if variant.startswith("fgmres"):
        from pyamg.krylov import fgmres

        x, info = fgmres(op, b, M=M, tol=1e-12, restart=int(variant[6:]), maxiter=50)
    elif variant.startswith("gcrot"):
        m, k = (int(s) for s in variant[5:].split("_"))
        x, info = spla.gcrotmk(op, b, M=M, rtol=1e-12, atol=0.0, m=m, k=k, maxiter=500)
    elif variant == "library":
        x, info = fac.solve(b, transpose), 0
        count[0] = fac.iterations
    else:
        raise SystemExit(f"unknown variant {variant!r}")
    return x, info, count[0]


def main(name, variants):
    A, pts, dim = solvers._load(name)

    class P:  # the pattern interface HostSolver needs
        shape, indptr, indices = A.shape, A.indptr, A.indices

    host = _host.HostSolver(P, "block_jacobi", dim, points=pts)
    if os.environ.get("GROUP"):
        host.groups = _block_jacobi.groups_of(pts, A.shape[0] // dim, dim, int(os.environ["GROUP"]))
    t0 = time.perf_counter()
    fac = host.factor(A.data)
    t_factor = time.perf_counter() - t0
    print(
        f"{name}: {A.shape[0]} dofs, {len(host.groups)} groups, factor {t_factor:.2f} s, "
        f"{fac.nbytes / 1e9:.2f} GB counted, resident {_status()['VmRSS']:.2f} GB",
        flush=True,
    )
    b = np.random.default_rng(0).standard_normal(A.shape[0])
    for variant in variants:
        for transpose in (False, True):
            op = A.T if transpose else A
            reset_peak()
            r0 = _status()["VmRSS"]
            t0 = time.perf_counter()
            x, info, its = _solve(variant, op, b, fac, transpose)
            dt = time.perf_counter() - t0
            res = np.linalg.norm(op @ x - b) / np.linalg.norm(b)
            print(
                f"  {variant:12s} {'A^T' if transpose else 'A  '} {dt:7.2f} s  iterations {its:4d}"
                f"  info {info}  residual {res:.1e}  peak+ {_status()['VmHWM'] - r0:.2f} GB",
                flush=True,
            )


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2].split(","))
