"""Where ``omega_max`` (hence ``critical_dt``) spends its time on a large cloud, and what each
ARPACK setting gives (benchmarks/README.md, "Spectra").

The 2D impulse bar at ``--n`` particles, k = 9 (the dynamics benchmark's discretisation),
traction or all-displacement boundaries. Prints the condensed matvec's median time, then for
each ``k,ncv,tol`` setting (300 restarts at most) the wall time, the matvec count and the time
spent in them (the rest is ARPACK's own work: re-orthogonalising against ``ncv`` vectors of
the interior dofs' length), and ``omega = sqrt(max |lambda|)`` relative to the first setting.

    python benchmarks/omega_max_cost.py --n 100000 6,40,1e-4 6,40,1e-3 6,20,3e-4 1,20,1e-4
"""

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402
import scipy.sparse.linalg as spla  # noqa: E402

import mfpm_jax as mf  # noqa: E402
from mfpm_jax import _spectral  # noqa: E402
from mfpm_jax._condense import blocks  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--bc", choices=("traction", "displacement"), default="traction")
    ap.add_argument("settings", nargs="+", help="k,ncv,tol (the library's: 6,40,1e-4)")
    args = ap.parse_args()
    prob = mf.scenes.impulse_bar(n=args.n).problem
    if args.bc == "displacement":
        prob = mf.Problem(prob.cloud, prob.material, {t: mf.Displacement(0.0) for t in (1, 2, 3)})
    disc = mf.discretize(prob, k=9)
    nI = len(blocks(disc.structure).I)
    op = _spectral._host(_spectral.condensed_matvec(disc, disc.problem.material))
    v0 = np.random.default_rng(0).standard_normal(nI)
    op(v0)  # compile
    ts = []
    for _ in range(5):
        t0 = time.perf_counter()
        op(v0)
        ts.append(time.perf_counter() - t0)
    print(f"N {disc.n}, {nI} interior dofs, matvec {np.median(ts) * 1e3:.2f} ms", flush=True)
    ref = None
    for s in args.settings:
        k, ncv, tol = s.split(",")
        count = [0, 0.0]

        def mv(v, count=count):
            t0 = time.perf_counter()
            out = op(v)
            count[0] += 1
            count[1] += time.perf_counter() - t0
            return out

        t0 = time.perf_counter()
        try:
            lam = _spectral._arpack(
                mv, nI, int(k), "LM", v0, tol=float(tol), ncv=int(ncv), maxiter=300
            )
            omega = float(np.sqrt(np.max(np.abs(lam))))
        except spla.ArpackNoConvergence:
            omega = float("nan")
        wall = time.perf_counter() - t0
        ref = omega if ref is None else ref
        print(
            f"k={k} ncv={ncv} tol={tol}: {wall:.1f} s, {count[0]} matvecs ({count[1]:.1f} s),"
            f" omega {omega:.15g}, relative to the first {abs(omega - ref) / ref:.1e}",
            flush=True,
        )


if __name__ == "__main__":
    main()
