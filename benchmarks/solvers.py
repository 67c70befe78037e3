"""Linear-solver table on the project's own row-equilibrated static matrices.

Each (matrix, solver, threads) cell runs in a fresh process: the matrix (saved once by
``dump``) is loaded, factorised through the solver layer's factor class, solved with a random
right-hand side and with its transpose, and the process's peak resident memory is read.
Reported: factor time, solve and transposed-solve time (medians of 3), each as wall time
and as the process's CPU time (``cpu_*``: on a loaded machine the 1-thread CPU time is the
fair measure of work; wall time there mostly measures the queue), fill nnz(factor) /
nnz(A), peak RSS, relative residuals and GMRES iterations.

    python benchmarks/solvers.py dump kirsch 16000          # -> /tmp/mfpm_solver_mats/...
    python benchmarks/solvers.py dump kirsch 128000 --order=2  # -> .../kirsch-128000-o2.npz
    python benchmarks/solvers.py cell kirsch-16000 pardiso 1 # one cell, one JSON line
    python benchmarks/solvers.py table kirsch-16000 lame-5000 --solvers superlu,pardiso \
        --threads 1,2                                        # -> results/solvers.csv
    python benchmarks/solvers.py refactor kirsch-16000       # PARDISO analysis reuse
    python benchmarks/solvers.py kbb                         # dynamics K_BB solve per step
    python benchmarks/solvers.py table lame-50000 --solvers=block_jacobi,block_jacobi_1level \
        --timeout=1800                                       # with and without the coarse space
    python benchmarks/solvers.py table lame-50000 --solvers=block_jacobi,block_jacobi_serial \
        --threads=2 --timeout=1800                           # blocks side by side or not
    python benchmarks/solvers.py table lame-50000 --solvers=block_jacobi_g1250,block_jacobi_g600 \
        --threads=2 --solves=1                               # block size
    python benchmarks/solvers.py table kirsch-16000 --solvers=pardiso,pardiso_mixed  # precision
    python benchmarks/solvers.py table lame-50000 --solvers=block_jacobi_float64,block_jacobi \
        --threads=1,2                                        # float32 or float64 blocks

``block_jacobi_1level`` is block Jacobi without its coarse correction (``HostSolver.coarse``),
``block_jacobi_serial`` factors and solves its blocks one after another, with MKL's threads
inside each (``HostSolver.block_workers = 1``; the default runs one block per thread).
``block_jacobi_g<m>`` uses groups of m particles instead of ``_host.BLOCK_PARTICLES``.
``block_jacobi_float64`` factors its PARDISO blocks in float64 (plain GMRES), where the
default factors them in float32 (flexible GMRES). ``pardiso`` is PARDISO's float64 LU,
``pardiso_mixed`` its float32 LU with float64-refined solves (``HostSolver.mixed``; the
library picks it by size, ``_host.MIXED_MIN_DOFS``).
``--solves=`` sets how many solves (and transposed solves) each cell times (default 3).

Threads: ``MKL_NUM_THREADS`` / ``OMP_NUM_THREADS`` set in the child process.
"""

from __future__ import annotations

import csv
import json
import os
import resource
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
RESULTS = os.path.join(HERE, "results")
MATS = os.environ.get("MFPM_SOLVER_MATS", "/tmp/mfpm_solver_mats")
FIELDS = [
    "matrix",
    "n_dofs",
    "nnz",
    "solver",
    "threads",
    "t_factor",
    "t_solve",
    "t_solve_T",
    "cpu_factor",
    "cpu_solve",
    "cpu_solve_T",
    "fill",
    "peak_rss_gb",
    "residual",
    "residual_T",
    "iterations",
    "note",
]


def _equilibrated(scene, n, order=None):
    import jax

    jax.config.update("jax_enable_x64", True)
    import scipy.sparse as sp

    import mfpm_jax as mf
    from mfpm_jax._assembly import matrix_values

    s = {"kirsch": mf.scenes.kirsch, "lame": mf.scenes.lame_sphere}[scene](n=n)
    disc = s.discretize(solver="superlu", **({} if order is None else {"order": order}))
    st, dim = disc.structure, disc.dim
    lam, mu = disc.problem.material.lame(dim)
    data = np.asarray(matrix_values(st.pattern, st.plan, disc.d2, disc.d1, lam, mu, dim))
    A = sp.csr_matrix((data, st.pattern.indices, st.pattern.indptr), shape=st.pattern.shape)
    r = abs(A).max(axis=1).toarray().ravel()
    return sp.diags(1 / r) @ A, np.asarray(disc.points), dim


def dump(scene, n, order=None):
    """Save the scene's equilibrated matrix (its default Taylor order, or ``--order=p``,
    which names the file ``<scene>-<n>-o<p>``)."""
    import scipy.sparse as sp

    os.makedirs(MATS, exist_ok=True)
    A, pts, dim = _equilibrated(scene, int(float(n)), None if order is None else int(order))
    A = A.tocsr()
    A.sum_duplicates()  # canonical CSR (sorted, no duplicates), as build_pattern makes it
    path = os.path.join(MATS, f"{scene}-{n}" + ("" if order is None else f"-o{order}") + ".npz")
    sp.save_npz(path, A.tocsr())
    np.save(path[:-4] + "-points.npy", pts)
    print(f"{path}: {A.shape[0]} dofs, nnz {A.nnz}, dim {dim}")


def _load(name):
    import scipy.sparse as sp

    path = os.path.join(MATS, name + ".npz")
    A = sp.load_npz(path).tocsr()
    pts = np.load(path[:-4] + "-points.npy")
    return A, pts, pts.shape[1]


def cell(name, solver, threads, solves=3):
    """One cell of the table (run in a fresh process by ``table``)."""
    from mfpm_jax._linsolve import _block_jacobi, _host

    A, pts, dim = _load(name)

    class P:  # the pattern interface HostSolver needs
        shape, indptr, indices = A.shape, A.indptr, A.indices

    variant = solver if solver.startswith(("block_jacobi_", "pardiso_")) else None
    base = "block_jacobi" if solver.startswith("block_jacobi_") else solver.split("_")[0]
    host = _host.HostSolver(P, base if variant else solver, dim, points=pts)
    if base == "pardiso":  # a fixed precision, whatever the size picks
        host.mixed = variant == "pardiso_mixed"
    if variant == "block_jacobi_float64":  # float64 blocks (default: float32 under FGMRES)
        host.mixed = False
    host.coarse = variant != "block_jacobi_1level"
    if variant == "block_jacobi_serial":
        host.block_workers = 1
    if variant and variant.startswith("block_jacobi_g"):  # groups of this many particles
        size = int(variant[len("block_jacobi_g") :])
        host.groups = _block_jacobi.groups_of(pts, A.shape[0] // dim, dim, size)
    rng = np.random.default_rng(0)
    b = rng.standard_normal(A.shape[0])
    t0, c0 = time.perf_counter(), time.process_time()
    fac = host.factor(A.data)
    t_f, c_f = time.perf_counter() - t0, time.process_time() - c0
    ts, tt, cs, ct = [], [], [], []
    for _ in range(int(solves)):
        t0, c0 = time.perf_counter(), time.process_time()
        x = fac.solve(b)
        ts.append(time.perf_counter() - t0), cs.append(time.process_time() - c0)
        t0, c0 = time.perf_counter(), time.process_time()
        xt = fac.solve(b, True)
        tt.append(time.perf_counter() - t0), ct.append(time.process_time() - c0)
    res = float(np.linalg.norm(A @ x - b) / np.linalg.norm(b))
    res_t = float(np.linalg.norm(A.T @ xt - b) / np.linalg.norm(b))
    note = getattr(fac, "fallback_reason", "")
    if variant and variant.startswith("block_jacobi_g"):
        note = f"{len(host.groups)} groups, factor {fac.nbytes / 1e9:.2f} GB counted; " + note
    if variant == "pardiso_mixed":  # refinements: of the last solve (a transposed one)
        note = f"{fac.precision}, {fac.refinements} refinement steps; " + note
    out = {
        "matrix": name,
        "n_dofs": A.shape[0],
        "nnz": A.nnz,
        "solver": variant or host.method,
        "threads": threads,
        "t_factor": round(t_f, 3),
        "t_solve": round(float(np.median(ts)), 4),
        "t_solve_T": round(float(np.median(tt)), 4),
        "cpu_factor": round(c_f, 3),
        "cpu_solve": round(float(np.median(cs)), 4),
        "cpu_solve_T": round(float(np.median(ct)), 4),
        "fill": round(float(fac.fill), 2),
        "peak_rss_gb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6, 3),
        "residual": f"{res:.1e}",
        "residual_T": f"{res_t:.1e}",
        "iterations": getattr(fac, "iterations", ""),
        "note": note,
    }
    print(json.dumps(out), flush=True)


def _child(args, threads, timeout):
    env = dict(
        os.environ,
        MKL_NUM_THREADS=str(threads),
        OMP_NUM_THREADS=str(threads),
        OPENBLAS_NUM_THREADS=str(threads),
        PYTHONPATH=os.path.dirname(HERE),
    )
    try:
        p = subprocess.run(
            [sys.executable, __file__, *args],
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout,
        )
    except subprocess.TimeoutExpired:
        return None, f"timeout {timeout} s"
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    if p.returncode != 0 or not lines:
        return None, (p.stderr.strip().splitlines() or ["failed"])[-1][:200]
    return json.loads(lines[-1]), ""


def table(names, solvers, threads, timeout=600, solves=3):
    os.makedirs(RESULTS, exist_ok=True)
    path = os.path.join(RESULTS, "solvers.csv")
    new = not os.path.exists(path)
    with open(path, "a", newline="") as fh:
        w = csv.DictWriter(fh, FIELDS)
        if new:
            w.writeheader()
        for name in names:
            for t in threads:
                for s in solvers:  # interleaved: the solvers of one matrix run back to back
                    row, err = _child(["cell", name, s, str(t), str(solves)], t, timeout)
                    if row is None:
                        row = {"matrix": name, "solver": s, "threads": t, "note": err}
                    print(json.dumps(row), flush=True)
                    w.writerow(row)
                    fh.flush()


def refactor(name, repeats=3):
    """PARDISO: a new factor of the same pattern (values perturbed by up to 1 %, entry by
    entry): from scratch, with the kept permutation only (phase 11 and 22), and on the kept
    analysis (phase 22 alone, the library's path). The variants alternate within each repeat."""
    from mfpm_jax._linsolve import _pardiso

    A, _, _ = _load(name)
    rng = np.random.default_rng(0)
    first = _pardiso.Ordering()
    _pardiso.PardisoFactor(A, first).close()  # its handle stays offered for the pattern
    variants = ("fresh ordering", "kept permutation", "kept analysis")
    times = {v: ([], []) for v in variants}
    resid = {}
    b = np.ones(A.shape[0])
    for _ in range(repeats):
        B = A.copy()
        B.data *= 1.0 + 0.01 * rng.random(B.nnz)
        for label in variants:
            o = None
            if label == "kept permutation":
                o = _pardiso.Ordering()
                o.perm = first.perm
            elif label == "kept analysis":
                o = first
            t0, c0 = time.perf_counter(), time.process_time()
            f = _pardiso.PardisoFactor(B, o)
            times[label][0].append(time.perf_counter() - t0)
            times[label][1].append(time.process_time() - c0)
            assert f.reused_analysis == (label == "kept analysis")
            resid[label] = np.linalg.norm(B @ f.solve(b) - b) / np.linalg.norm(b)
            f.close()
    for label in variants:
        ts, cs = times[label]
        print(
            f"{name}: PARDISO factor with {label}: median wall {np.median(ts):.3f} s, CPU "
            f"{np.median(cs):.3f} s (CPU runs {', '.join(f'{t:.3f}' for t in cs)}), "
            f"residual {resid[label]:.1e}",
            flush=True,
        )


def kbb(n=100_000, steps=200):
    """Per-step host K_BB solve of the 2D bar's condensed dynamics: SuperLU vs PARDISO."""
    import scipy.sparse as sp

    from mfpm_jax._linsolve import _pardiso, _superlu

    A, _, _ = _load(f"kbb-{n}")
    b = np.random.default_rng(0).standard_normal(A.shape[0])
    for name, make in (("superlu", _superlu.SuperLUFactor), ("pardiso", _pardiso.PardisoFactor)):
        f = make(sp.csr_matrix(A))
        f.solve(b)
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(steps):
            f.solve(b)
        print(
            f"K_BB {A.shape[0]} rows, {name}: wall {1e3 * (time.perf_counter() - t0) / steps:.3f}"
            f" ms, CPU {1e3 * (time.process_time() - c0) / steps:.3f} ms per solve",
            flush=True,
        )


if __name__ == "__main__":
    cmd, args = sys.argv[1], [a for a in sys.argv[2:] if not a.startswith("--")]
    opts = dict(a[2:].split("=", 1) for a in sys.argv[2:] if a.startswith("--") and "=" in a)
    if cmd == "dump":
        dump(*args, order=opts.get("order"))
    elif cmd == "cell":
        cell(args[0], args[1], int(args[2]), *args[3:4])
    elif cmd == "table":
        table(
            args,
            opts.get("solvers", "superlu,pardiso").split(","),
            [int(t) for t in opts.get("threads", "1").split(",")],
            int(opts.get("timeout", 600)),
            int(opts.get("solves", 3)),
        )
    elif cmd == "refactor":
        refactor(args[0])
    elif cmd == "kbb":
        kbb(*[int(a) for a in args])
    else:
        raise SystemExit(__doc__)
