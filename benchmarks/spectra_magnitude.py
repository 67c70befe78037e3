"""omega_max's ARPACK setting: the top eigenvalue alone against the top few, on scenes and
user squares (benchmarks/README.md, "Spectra").

For each cloud it prints max |lambda| of K~/rho's relative error (as omega = sqrt) and the
matvec count of three settings, each capped at 300 restarts, against a dense eigensolve
where the cloud is small enough, then the library's ``omega_max`` time.

    python benchmarks/spectra_magnitude.py            # bar, annulus, squares (about 1 min)
    python benchmarks/spectra_magnitude.py --big      # adds the 100 x 100 user square
"""

import argparse
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402
import scipy.sparse.linalg as spla  # noqa: E402

import mfpm_jax as mf  # noqa: E402
from mfpm_jax import _spectral  # noqa: E402
from mfpm_jax._condense import blocks  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
from test_default_stability import box_problem  # noqa: E402  (the issue's user square)

SETTINGS = [(1, 20, 1e-6), (1, 20, 1e-4), (6, 40, 1e-4)]  # (k, ncv, tol); the last is used


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--big", action="store_true")
    args = ap.parse_args()
    cases = {
        "impulse_bar n=1000": lambda: mf.scenes.impulse_bar(n=1000).discretize(),
        "annulus n=1000": lambda: mf.scenes.annulus(n=1000).discretize(),
        "square 30x30": lambda: mf.discretize(box_problem(30, 2, "DTDT")),
        "square 30x30 jitter 0.2": lambda: mf.discretize(box_problem(30, 2, "DTDT", jitter=0.2)),
    }
    if args.big:
        cases["square 100x100"] = lambda: mf.discretize(box_problem(100, 2, "DTDT"))
    for name, make in cases.items():
        disc = make()
        nI = len(blocks(disc.structure).I)
        ref = None
        if nI <= 4000:
            lam = np.linalg.eigvals(_spectral.dense_condensed(disc))
            ref = float(np.sqrt(np.abs(lam).max()))
        op = _spectral._host(_spectral.condensed_matvec(disc, disc.problem.material))
        count = [0]

        def mv(v, op=op, count=count):
            count[0] += 1
            return op(v)

        A = spla.LinearOperator((nI, nI), matvec=mv, dtype=np.float64)
        v0 = np.random.default_rng(0).standard_normal(nI)
        ws = []
        for k, ncv, tol in SETTINGS:
            count[0] = 0
            try:
                ev = spla.eigs(
                    A,
                    k=k,
                    which="LM",
                    v0=v0,
                    tol=tol,
                    ncv=ncv,
                    maxiter=300,
                    return_eigenvectors=False,
                )
                w = float(np.sqrt(np.abs(ev).max()))
                ws.append(w)
                err = f"{abs(w - ref) / ref:.1e}" if ref else "-"
                print(
                    f"{name:26s} nI={nI:6d} k={k:2d} ncv={ncv} tol={tol:.0e}: "
                    f"omega err {err}, {count[0]} matvecs",
                    flush=True,
                )
            except spla.ArpackNoConvergence:
                print(
                    f"{name:26s} nI={nI:6d} k={k:2d} ncv={ncv} tol={tol:.0e}: "
                    f"no convergence, {count[0]} matvecs",
                    flush=True,
                )
        t = time.perf_counter()
        w = _spectral.omega_max(disc)
        spread = f", spread {abs(w - ws[-1]) / w:.1e} to the top-6 run" if ws else ""
        print(f"{name:26s} omega_max() = {w:.10g} in {time.perf_counter() - t:.1f} s{spread}")


if __name__ == "__main__":
    main()
