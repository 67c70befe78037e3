"""What ARPACK's right-most eigenvalues of the first-order system cost in ``spectrum``.

Above ``dense_max``, :func:`mfpm_jax.stability.spectrum` asks ARPACK ("LR") for the right-most
eigenvalues of ``[[0, I], [A, 0]]``. This script counts its matvecs and wall time on the 2D
bar (plain scheme, ``dense_max=10`` to force the sparse path), with ARPACK's restart cap as it
is and capped lower, against the growth rate of the dense spectrum.

    python benchmarks/spectra_first_order.py
"""

from __future__ import annotations

import time

import jax
import scipy.sparse.linalg as spla

import mfpm_jax as mf
from mfpm_jax import _spectral

jax.config.update("jax_enable_x64", True)

CASES = ((150, 13, "voronoi"), (150, 9, "voronoi"), (1500, 13, "voronoi"), (1500, 13, "kernel"))
CAPS = (None, 300, 100)  # restarts of the "LR" call; None: spectrum's own setting
_eigs = spla.eigs


def main() -> None:
    cap, calls = [None], []

    def counted(A, **kw):
        count = [0]

        def mv(v):
            count[0] += 1
            return A.matvec(v)

        B = spla.LinearOperator(A.shape, matvec=mv, dtype=A.dtype)
        if kw.get("which") == "LR" and cap[0]:
            kw["maxiter"] = cap[0]
        t0 = time.perf_counter()
        try:
            return _eigs(B, **kw)
        finally:
            calls.append((kw.get("which"), count[0], time.perf_counter() - t0))

    _spectral.spla.eigs = counted
    print("| bar n | N | k | weights | LR restarts cap | LR matvecs | LR s | growth | dense |")
    print("|---|---|---|---|---|---|---|---|---|")
    for n, k, weights in CASES:
        disc = mf.discretize(mf.scenes.impulse_bar(n=n).problem, k=k, weights=weights)
        dense = mf.stability.spectrum(disc, stabilization=None, dense_max=10**5).growth_rate
        for c in CAPS:
            cap[0] = c
            disc._cache.clear()
            calls.clear()
            sp = mf.stability.spectrum(disc, dense_max=10, stabilization=None)
            (_, m, s) = next(x for x in calls if x[0] == "LR")
            print(
                f"| {n} | {disc.n} | {k} | {weights} | {c or _spectral.ARPACK_MAXITER} | {m} "
                f"| {s:.2f} | {sp.growth_rate:.6g} | {dense:.6g} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
