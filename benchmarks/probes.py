"""Small measurements quoted in README.md and the issue notes, one subcommand each.

python benchmarks/probes.py annulus_order   # annulus displacement_l2 over 4 sizes, order
python benchmarks/probes.py float32         # bar stress_l2 in float64 and float32
python benchmarks/probes.py kirsch_float32 1000,4000  # Kirsch order 4 errors, float64 / float32
python benchmarks/probes.py arpack          # critical_dt ARPACK settings: |lambda|, matvecs, s
python benchmarks/probes.py first_call      # annulus N=1e3: discretize, critical_dt, simulate
python benchmarks/probes.py caughey_cost    # default damping vs plain: ms/step, total time
python benchmarks/probes.py alpha_thresholds bar 13 kernel 150,300,600  # Caughey alpha table
python benchmarks/probes.py force_layout    # interior force layouts vs scipy CSR, ms/apply
python benchmarks/probes.py callback_cost   # per-step cost of the host K_BB solve (2D bar)
python benchmarks/probes.py splu_ordering [--rss]  # SuperLU orderings: time, fill, error
python benchmarks/probes.py solver_3d [3310 10094]  # Lame k=60: direct / ILU / block Jacobi
python benchmarks/probes.py boundary_gmres [--float32]  # K_BB dense / host / gmres agreement
python benchmarks/probes.py annulus_spectra  # annulus growth and critical step, orders 2 / 4
python benchmarks/probes.py warm_resolve [8000 [g [4]]]  # Kirsch: solve_static, new E, 4 times
python benchmarks/probes.py neighbours_cost  # the neighbour stage of four scenes' discretize
python benchmarks/probes.py pardiso_orderings kirsch-16000  # PARDISO ordering/matching variants
python benchmarks/probes.py pardiso_memory kirsch-16000  # RSS as shared-analysis factors go
python benchmarks/probes.py mixed_precision 4000,16000 [4]  # Kirsch solve: float64 / mixed LU
python benchmarks/probes.py fem_mixed 13000,53000  # P2 graded: float64 / mixed Cholesky
python benchmarks/probes.py incompressible [4000]  # plane strain nu -> 0.5: when float32 fails
python benchmarks/probes.py pattern 4000,16000  # build_pattern: direct vs sorted COO
python benchmarks/probes.py sif_rate 4000,16000,64000  # Kirsch o4: solution vs stencil error
python benchmarks/probes.py reruns kirsch:7000 impulse_bar:600  # run() 3 times: s, compiles
python benchmarks/probes.py radial_orders  # Kirsch radial exponent 1 / 1.25 at orders 4 and 2
python benchmarks/probes.py critical_dt_again 100000  # bar: discretize + critical_dt, twice
python benchmarks/probes.py order4_k 30/37 25/33  # Kirsch order 4: k in / k boundary, warm s
python benchmarks/probes.py system_values 5500,16000  # static system: gather vs scatter-add
python benchmarks/probes.py condensed_build 100000,1000000  # dynamics' condensed blocks: s, MB
python benchmarks/probes.py condensed_force 100000,1000000  # ARPACK's matvec: one pass / blocks
"""

import sys
import time

import jax
import numpy as np

import mfpm_jax as mf


def annulus_order():
    jax.config.update("jax_enable_x64", True)
    for k, w, st in ((13, "kernel", "caughey"), (13, "kernel", "none"), (9, "voronoi", "none")):
        ns, es = [], []
        for n in (250, 500, 1000, 2000):
            r = mf.scenes.annulus(n=n).run(k=k, weights=w, stabilization=st)
            ns.append(r["n_particles"])
            es.append(r["errors"]["displacement_l2"])
        order = np.polyfit(np.log(np.asarray(ns, float) ** -0.5), np.log(es), 1)[0]
        print(
            f"k = {k} {w} {st}: N {ns} displacement_l2 {[f'{e:.2e}' for e in es]} order {order:.2f}"
        )


def float32():
    sc = mf.scenes.impulse_bar(n=300)
    for x64 in (True, False):
        jax.config.update("jax_enable_x64", x64)
        r = sc.run(t_end=1.5)
        print(
            f"x64={x64}: N {r['n_particles']} stress_l2 {r['errors']['stress_l2']:.6e} "
            f"stable {r['stable']}"
        )


def kirsch_float32():
    """Kirsch at the scene defaults (order 4): errors in float64, then float32, each size a
    scene run of its own. The stencil table is the same in both (tests/test_high_order.py), so
    the difference is the float32 weights and stresses. ``argv``: sizes."""
    sizes = [int(v) for v in (sys.argv[2] if len(sys.argv) > 2 else "1000,4000").split(",")]
    for x64 in (True, False):
        jax.config.update("jax_enable_x64", x64)
        for n in sizes:
            r = mf.scenes.kirsch(n=n).run(timing=False)
            e = r["errors"]
            print(
                f"x64={x64}: N {r['n_particles']} sif_error {e['sif_error']:.3e} "
                f"displacement_l2 {e['displacement_l2']:.3e} "
                f"hole_stress_max {e['hole_stress_max']:.3e} stress_l2 {e['stress_l2']:.3e}",
                flush=True,
            )


def arpack():
    import jax.numpy as jnp
    import scipy.sparse.linalg as spla

    from mfpm_jax._condense import blocks
    from mfpm_jax._dynamics import _condensed_matvec

    jax.config.update("jax_enable_x64", True)
    sc = mf.scenes.impulse_bar(n=10_000)
    disc = mf.discretize(sc.problem, k=9)
    op = _condensed_matvec(disc, sc.problem.material)
    nI = len(blocks(disc.structure).I)
    v0 = np.random.default_rng(0).standard_normal(nI)
    op(jnp.asarray(v0))
    for tol, ncv in ((1e-6, 40), (1e-4, 20)):
        count = [0]

        def mv(v):
            count[0] += 1
            return np.asarray(op(jnp.asarray(v)))

        t = time.perf_counter()
        lam = spla.eigs(
            spla.LinearOperator((nI, nI), matvec=mv),
            k=1,
            which="LM",
            v0=v0,
            tol=tol,
            ncv=ncv,
            maxiter=20000,
            return_eigenvectors=False,
        )
        print(
            f"tol {tol:g} ncv {ncv}: |lambda| {abs(lam[0]):.10g} matvecs {count[0]} "
            f"{time.perf_counter() - t:.2f} s"
        )


def first_call():
    jax.config.update("jax_enable_x64", True)
    sc = mf.scenes.annulus(n=1000)
    t = time.perf_counter()
    disc = mf.discretize(sc.problem, k=13, weights="kernel")
    print(f"discretize {time.perf_counter() - t:.2f} s")
    t = time.perf_counter()
    mf.critical_dt(disc)
    print(f"critical_dt {time.perf_counter() - t:.2f} s")
    t = time.perf_counter()
    jax.block_until_ready(mf.simulate(disc, 1.0).displacement)
    print(f"first simulate {time.perf_counter() - t:.2f} s")


def caughey_cost():
    """Warm time per step of the default Caughey damping against the plain scheme (bar, k = 9
    kernel), same dt, same process, medians of 3; and the time to t = 3 with each scheme's
    own dt=None (step-count ratio included)."""
    jax.config.update("jax_enable_x64", True)
    obs = lambda t, u: u[0, 0]
    for n, steps in ((4000, 2000), (20000, 500), (100000, 100)):
        disc = mf.discretize(mf.scenes.impulse_bar(n=n).problem, k=9, weights="kernel")
        dt = 0.5 * mf.critical_dt(disc)  # valid for both schemes
        per = {}
        for st in ("none", "caughey"):
            run = lambda: jax.block_until_ready(
                mf.simulate(
                    disc, steps * dt, dt=dt, save_every=steps, observe=obs, stabilization=st
                ).observed
            )
            run()
            ts = []
            for _ in range(3):
                t0 = time.perf_counter()
                run()
                ts.append(time.perf_counter() - t0)
            per[st] = float(np.median(ts)) / steps
        crit = {st: mf.critical_dt(disc, stabilization=st) for st in ("none", "caughey")}
        total = {st: per[st] * np.ceil(3.0 / (0.9 * crit[st])) for st in per}
        print(
            f"N {disc.n}: ms/step plain {1e3 * per['none']:.3f} caughey "
            f"{1e3 * per['caughey']:.3f} (x{per['caughey'] / per['none']:.2f}); critical dt "
            f"ratio {crit['caughey'] / crit['none']:.3f}; time to t = 3 "
            f"x{total['caughey'] / total['none']:.2f}",
            flush=True,
        )


def alpha_thresholds():
    """Smallest Caughey alpha (C = alpha (h/c)^(2p-1) (-A)^p) with growth <= 1e-6, p = 1, 2, 3,
    exact per eigenvalue of the dense spectrum: the table in benchmarks/README.md, "Stability".
    ``python benchmarks/probes.py alpha_thresholds [scene k weights n1,n2,...]``."""
    from mfpm_jax._stabilize import local_lengths

    jax.config.update("jax_enable_x64", True)
    scenes = {
        "bar": mf.scenes.impulse_bar,
        "annulus": mf.scenes.annulus,
        "bar3d": mf.scenes.impulse_bar_3d,
    }
    args = sys.argv[2:] or ["bar", "13", "kernel", "150,300,600"]
    name, k, w, ns = args[0], int(args[1]), args[2], [int(v) for v in args[3].split(",")]
    for n in ns:
        for jit in (0.0, 0.2):
            disc = mf.discretize(scenes[name](n=n, jitter=jit).problem, k=k, weights=w)
            lam = mf.stability.spectrum(disc).eigenvalues.astype(complex)
            h = float(np.mean(local_lengths(disc)))
            c = float(disc.problem.material.wave_speed(disc.dim))
            out = []
            for p in (1, 2, 3):
                for a in (1e-3, 3e-3, 1e-2, 3e-2, 1e-1, 3e-1, 1.0):
                    cr = a * (h / c) ** (2 * p - 1) * (-lam) ** p
                    root = np.sqrt(cr * cr + 4 * lam)
                    if max(((-cr + root) / 2).real.max(), ((-cr - root) / 2).real.max()) <= 1e-6:
                        out.append(f"p{p}: {a:g}")
                        break
                else:
                    out.append(f"p{p}: none <= 1")
            print(name, k, w, disc.n, f"jitter {jit}", *out, flush=True)


def force_layout():
    """Interior force K_II s_I + K_IB s_B of the condensed dynamics, per application (50 in a
    jitted loop, medians of 5): the per-dof padded rows (ELL) used before, the particle-block
    gather of ``_condense`` (multiply-and-sum, and as an einsum), and scipy CSR. 2D bar k = 9
    (N = 1e5) and 3D bar k = 19 (N = 2e4). ``probes.py force_layout [2:N 3:N ...]``."""
    import jax.numpy as jnp
    import scipy.sparse as sp
    from dynamics import med

    from mfpm_jax._assembly import matrix_values
    from mfpm_jax._condense import _ell, _ell_matvec, blocks, navier_blocks

    jax.config.update("jax_enable_x64", True)
    reps = 50

    def per_apply(f, *args):
        run = jax.jit(lambda a, *r: jax.lax.fori_loop(0, reps, lambda i, x: x + 1e-9 * f(x, *r), a))
        run(*args).block_until_ready()
        return med(lambda: run(*args).block_until_ready(), 5) / reps

    specs = sys.argv[2:] or ["2:100000", "3:20000"]
    for spec in specs:
        dim, n = (int(v) for v in spec.split(":"))
        scene = mf.scenes.impulse_bar if dim == 2 else mf.scenes.impulse_bar_3d
        disc = mf.discretize(scene(n=n).problem, k=9 if dim == 2 else 19)
        st, bl = disc.structure, blocks(disc.structure)
        lam, mu = disc.problem.material.lame(dim)
        data = matrix_values(st.pattern, st.plan, disc.d2, disc.d1, lam, mu, dim)
        nI, nB = len(bl.I), len(bl.B)
        rng = np.random.default_rng(0)
        sI, sB = jnp.asarray(rng.standard_normal(nI)), jnp.asarray(rng.standard_normal(nB))
        # the per-dof padded rows (ELL) of K_II and K_IB that the block force replaced
        r, c = st.pattern.row_ids, st.pattern.indices
        is_b = np.zeros(st.pattern.shape[0], bool)
        is_b[bl.B] = True
        loc = np.empty(st.pattern.shape[0], np.int64)
        loc[bl.I], loc[bl.B] = np.arange(nI), np.arange(nB)
        ell = {}
        for k, cb in (("II", False), ("IB", True)):
            sel = np.flatnonzero(~is_b[r] & (is_b[c] == cb))
            pos, col = _ell(loc[r[sel]], loc[c[sel]], nI)
            ell[k] = (jnp.concatenate([data[sel], jnp.zeros(1)])[pos], jnp.asarray(col))

        def old(x, b):
            return _ell_matvec(*ell["II"], x) + _ell_matvec(*ell["IB"], b)

        nav, idx = navier_blocks(st, disc.d2, lam, mu), jnp.asarray(bl.nav_idx)

        def block(x, b, nav):  # as in _condense.condensed_operator
            G = jnp.concatenate([x, b]).reshape(-1, dim)[idx]
            return jnp.einsum("pcq,pq->pc", nav, G.reshape(G.shape[0], -1)).reshape(-1)

        def block_mulsum(x, b, nav):
            G = jnp.concatenate([x, b]).reshape(-1, dim)[idx]
            return jnp.sum(nav * G.reshape(G.shape[0], 1, -1), axis=2).reshape(-1)

        def block_einsum4(x, b, nav):
            G = jnp.concatenate([x, b]).reshape(-1, dim)[idx]
            return jnp.einsum("pcke,pke->pc", nav.reshape(nav.shape[0], dim, -1, dim), G).reshape(
                -1
            )

        err = float(
            jnp.max(jnp.abs(block(sI, sB, nav) - old(sI, sB))) / jnp.max(jnp.abs(old(sI, sB)))
        )
        t_old = per_apply(old, sI, sB)
        t_blk = per_apply(block, sI, sB, nav)
        t_mul = per_apply(block_mulsum, sI, sB, nav)
        t_e4 = per_apply(block_einsum4, sI, sB, nav)
        K = sp.csr_matrix(
            (np.asarray(data), st.pattern.indices, st.pattern.indptr), shape=st.pattern.shape
        )
        KI = K[bl.I]
        KII, KIB = KI[:, bl.I].tocsr(), KI[:, bl.B].tocsr()
        x, b = np.asarray(sI), np.asarray(sB)
        t_sp = med(lambda: [KII @ x + KIB @ b for _ in range(reps)], 5) / reps
        print(
            f"{dim}D N {disc.n} (K {idx.shape[1]}): ELL {1e3 * t_old:.3f} ms, block "
            f"{1e3 * t_blk:.3f} ms (x{t_old / t_blk:.2f}), as multiply-sum {1e3 * t_mul:.3f} ms, "
            f"as 4-index einsum {1e3 * t_e4:.3f} ms, "
            f"scipy CSR {1e3 * t_sp:.3f} ms (scipy/block {t_sp / t_blk:.2f}); block vs ELL "
            f"rel. diff {err:.1e}",
            flush=True,
        )


def callback_cost():
    """Per-step cost of the host K_BB solve in the condensed leapfrog (2D traction bar, k = 9,
    plain update): the warm step time as benchmarks/dynamics.py measures it, then again with
    the K_BB solve replaced by a scaling (wrong numbers, same shapes), and scipy's
    ``splu.solve`` of the same K_BB alone. ``probes.py callback_cost [N ...]``."""
    import scipy.sparse.linalg as spla
    from dynamics import bar_problem, med, scipy_blocks, time_mfpm

    import mfpm_jax._condense as condense

    jax.config.update("jax_enable_x64", True)
    real = condense.linear_solve
    for n in [int(v) for v in sys.argv[2:]] or [10000, 100000]:
        disc = mf.discretize(bar_problem(mf.scenes.impulse_bar, n, "traction"), k=9)
        dt = 0.5 * mf.critical_dt(disc, stabilization=None)
        steps = max(40, 6_000_000 // disc.n)
        t_real = time_mfpm(disc, dt, steps // 4, steps)[0]
        condense.linear_solve = lambda host, data, r: r * 1.0000001
        try:  # a new discretisation, so that nothing compiled with the real solve is reused
            disc = mf.discretize(bar_problem(mf.scenes.impulse_bar, n, "traction"), k=9)
            dt_none = 0.5 * mf.critical_dt(disc, stabilization=None)  # its own operator's
            t_none = time_mfpm(disc, dt_none, steps // 4, steps)[0]
        finally:
            condense.linear_solve = real
        KBB = scipy_blocks(disc)[3]
        lu = spla.splu(KBB, permc_spec="COLAMD")
        rhs = np.ones(KBB.shape[0])
        t_lu = med(lambda: [lu.solve(rhs) for _ in range(100)], 5) / 100
        print(
            f"N {disc.n} (K_BB {KBB.shape[0]} rows): step {1e3 * t_real:.3f} ms, without the "
            f"K_BB solve {1e3 * t_none:.3f} ms (the solve: {1e3 * (t_real - t_none):.3f} ms); "
            f"splu.solve alone {1e3 * t_lu:.3f} ms",
            flush=True,
        )


def splu_ordering():
    """SuperLU on the scene matrices, raw and row-equilibrated: COLAMD with partial pivoting
    against minimum degree on A + A^T with diagonal pivoting (``_linsolve._superlu.splu``):
    factorisation time, fill (L + U nnz / A nnz), normwise backward error on a random b, and
    the pattern's symmetric fraction. ``--rss``: peak resident memory and time of one
    ``kirsch(n=64000).run(order=2, solver="superlu")`` per ordering, each in a fresh process."""
    import subprocess

    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    from mfpm_jax._assembly import matrix_values

    jax.config.update("jax_enable_x64", True)
    if "--rss" in sys.argv:
        code = (
            "import sys, resource, time, jax; jax.config.update('jax_enable_x64', True)\n"
            "import mfpm_jax as mf; from mfpm_jax._linsolve import _superlu as L\n"
            "if sys.argv[1] == 'COLAMD':\n"
            "    L.splu = lambda A: L.spla.splu(A.tocsc(), permc_spec='COLAMD')\n"
            "t0 = time.perf_counter(); mf.scenes.kirsch(n=64000).run(order=2, solver='superlu')\n"
            "print(sys.argv[1], 'kirsch(n=64000).run():', round(time.perf_counter() - t0, 1),"
            " 's, peak RSS', round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6, 2),"
            " 'GB', flush=True)\n"
        )
        for spec in ("MMD_AT_PLUS_A", "COLAMD"):
            subprocess.run([sys.executable, "-c", code, spec], check=True)
        return
    cases = {
        "kirsch:16000": (mf.scenes.kirsch, 16000, 21, 2),
        "kirsch:64000": (mf.scenes.kirsch, 64000, 21, 2),
        "lame:3310": (mf.scenes.lame_sphere, 3310, 60, 3),
    }
    options = {
        "COLAMD": {"permc_spec": "COLAMD"},
        "MMD_AT_PLUS_A": {
            "permc_spec": "MMD_AT_PLUS_A",
            "diag_pivot_thresh": 0.1,
            "options": {"SymmetricMode": True},
        },
    }
    for name in [a for a in sys.argv[2:] if not a.startswith("-")] or list(cases):
        scene, n, k, dim = cases[name]
        disc = mf.discretize(scene(n=n).problem, k=k, weights="kernel")
        st = disc.structure
        lam, mu = disc.problem.material.lame(dim)
        data = np.asarray(matrix_values(st.pattern, st.plan, disc.d2, disc.d1, lam, mu, dim))
        A0 = sp.csr_matrix((data, st.pattern.indices, st.pattern.indptr), shape=st.pattern.shape)
        nz = abs(A0) > 0
        sym = nz.multiply(nz.T).nnz / A0.nnz
        b = np.random.default_rng(0).standard_normal(A0.shape[0])
        for eq in ("raw", "equilibrated"):
            A = A0 if eq == "raw" else sp.diags(1 / abs(A0).max(axis=1).toarray().ravel()) @ A0
            for spec, kw in options.items():
                t0 = time.perf_counter()
                lu = spla.splu(A.tocsc(), **kw)
                t = time.perf_counter() - t0
                x = lu.solve(b)
                eta = np.abs(A @ x - b).max() / (
                    spla.norm(A, np.inf) * np.abs(x).max() + np.abs(b).max()
                )
                print(
                    f"{name} (N {disc.n}, symmetric {sym:.3f}) {eq:12s} {spec:13s}: factor "
                    f"{t:6.2f} s, fill {(lu.L.nnz + lu.U.nnz) / A.nnz:5.1f}x, backward error "
                    f"{eta:.1e}",
                    flush=True,
                )


def solver_3d():
    """Lame octant (scene defaults, k = 60, kernel weights): the host solvers on the
    row-equilibrated matrix that solve_static factorises. Time of factorisation plus one
    solve (a random right-hand side), factor bytes over A's nnz, GMRES iterations, and the
    difference to the first solver's solution (the direct solvers are skipped above 40k
    dofs). ``benchmarks/solvers.py`` has the per-process table with peak memory."""
    import scipy.sparse as sp

    from mfpm_jax._assembly import matrix_values
    from mfpm_jax._linsolve import HostSolver, _krylov, available

    jax.config.update("jax_enable_x64", True)
    methods = [m for m in ("superlu", "pardiso", "ilu_gmres", "block_jacobi") if available(m)]
    for n in [int(float(a)) for a in sys.argv[2:]] or [3310, 10094]:
        disc = mf.discretize(mf.scenes.lame_sphere(n=n).problem, k=60, weights="kernel")
        st = disc.structure
        lam, mu = disc.problem.material.lame(3)
        data = np.asarray(matrix_values(st.pattern, st.plan, disc.d2, disc.d1, lam, mu, 3))
        A = sp.csr_matrix((data, st.pattern.indices, st.pattern.indptr), shape=st.pattern.shape)
        data = data / abs(A).max(axis=1).toarray().ravel()[st.pattern.row_ids]
        b = np.random.default_rng(0).standard_normal(A.shape[0])
        ref = None
        for method in methods:
            if method in ("superlu", "pardiso") and A.shape[0] > 40_000:
                continue
            host = HostSolver(st.pattern, method, 3, points=np.asarray(disc.points))
            calls = []
            gmres = _krylov.spla.gmres
            _krylov.spla.gmres = lambda *a, **k: gmres(
                *a, callback=lambda r: calls.append(1), callback_type="pr_norm", **k
            )
            try:
                t0 = time.perf_counter()
                x = host.solve(data, b)
                t = time.perf_counter() - t0
            finally:
                _krylov.spla.gmres = gmres
            ref = x if ref is None else ref
            diff = np.abs(x - ref).max() / np.abs(ref).max()
            print(
                f"lame N {disc.n} ({A.shape[0]} dofs, nnz {A.nnz}) {method:12s}: factor + "
                f"solve {t:6.2f} s, factor bytes / nnz {host.cache.nbytes(host) / A.nnz:5.1f}, "
                f"GMRES iterations {len(calls)}, rel. diff to the first {diff:.1e}",
                flush=True,
            )
            host.clear()
            del host


def boundary_gmres():
    """Trajectories of the 2D traction bar (N = 1 065, 150 steps, dt = 0.9 critical) with
    each ``boundary_solver`` against the dense inverse, undamped and Caughey; the gradient of
    a 40-step loss in E (float64 only); with ``--float32``, 200 steps in float32."""
    import jax.numpy as jnp

    f32 = "--float32" in sys.argv
    jax.config.update("jax_enable_x64", not f32)
    disc = mf.discretize(mf.scenes.impulse_bar(n=1000).problem, k=9)
    u0 = lambda x: jnp.stack([0.01 * jnp.sin(np.pi * x[:, 0]) * x[:, 1], 0 * x[:, 0]], 1)  # noqa: E731
    for stab in ("caughey", None):
        dt = 0.9 * mf.critical_dt(disc, stabilization=stab)
        n = 200 if f32 else 150
        run = {
            m: np.asarray(
                mf.simulate(
                    disc, n * dt, dt=dt, save_every=10, u0=u0, stabilization=stab,
                    boundary_solver=m,
                ).displacement,
                np.float64,
            )
            for m in ("dense", "host", "gmres")
        }  # fmt: skip
        ref = run["dense"]
        for m in ("host", "gmres"):
            err = np.abs(run[m] - ref).max() / np.abs(ref).max()
            print(f"{stab} {n} steps {m} vs dense: {err:.2e}", flush=True)
    if f32:
        return
    dt = 0.9 * mf.critical_dt(disc)

    def loss(E, m):
        mat = mf.Material(E=E, nu=disc.problem.material.nu, rho=disc.problem.material.rho)
        tr = mf.simulate(disc, 40 * dt, dt=dt, material=mat, u0=u0, boundary_solver=m)
        return jnp.sum(tr.displacement[-1] ** 2)

    E0 = float(disc.problem.material.E)
    g = {m: float(jax.grad(loss)(E0, m)) for m in ("dense", "gmres")}
    print(f"grad E: dense {g['dense']:.15e} gmres {g['gmres']:.15e} "
          f"rel {abs(g['gmres'] - g['dense']) / abs(g['dense']):.1e}")  # fmt: skip


def annulus_spectra():
    """Growth rate and critical step of the annulus scene (N = 300), plain and with the
    default Caughey damping, at Taylor orders 2 and 4, structured and jittered 0.2."""
    jax.config.update("jax_enable_x64", True)
    for jitter, seed in ((0.0, 0), (0.2, 0), (0.2, 1)):
        sc = mf.scenes.annulus(n=300, jitter=jitter, seed=seed)
        for order in (2, 4):
            disc = sc.discretize(order=order)
            plain = mf.stability.spectrum(disc, stabilization=None)
            damped = mf.stability.spectrum(disc, stabilization="caughey")
            print(
                f"jitter {jitter} seed {seed} order {order} k {disc.k}: growth plain "
                f"{plain.growth_rate:.3g} damped {damped.growth_rate:.3g}; critical step "
                f"damped / plain {damped.critical_dt / plain.critical_dt:.3f}",
                flush=True,
            )


def warm_resolve():
    """The Kirsch scene's warm re-solve: ``solve_static`` with a slightly different E (a new
    factorisation of the same pattern), ``repeats`` times after a first solve; wall seconds
    each and their median. ``argv``: sizes (comma-separated), the radial spacing exponent and
    the repeats (defaults 8000, 1, 4)."""
    import dataclasses
    import statistics

    jax.config.update("jax_enable_x64", True)
    sizes = [int(v) for v in (sys.argv[2] if len(sys.argv) > 2 else "8000").split(",")]
    g = float(sys.argv[3]) if len(sys.argv) > 3 else 1.0
    repeats = int(sys.argv[4]) if len(sys.argv) > 4 else 4
    for n in sizes:
        sc = mf.scenes.kirsch(n=n, radial_exponent=g)
        disc = sc.discretize()
        jax.block_until_ready(mf.solve_static(disc).displacement)
        mat = sc.problem.material
        ts = []
        for i in range(repeats):
            m = dataclasses.replace(mat, E=mat.E * (1 + 1e-12 * (i + 1)))
            t0 = time.perf_counter()
            jax.block_until_ready(mf.solve_static(disc, material=m).displacement)
            ts.append(time.perf_counter() - t0)
        print(
            f"Kirsch N = {disc.n}, g = {g:g}: warm re-solves {', '.join(f'{t:.3f}' for t in ts)} s"
            f" (median {statistics.median(ts):.4f} s)",
            flush=True,
        )
        disc.structure.solver.clear()


def neighbours_cost():
    """``discretize``'s neighbour stage (KD-tree query and tie completion) at each scene's
    defaults, median of 3 calls, seconds."""
    jax.config.update("jax_enable_x64", True)
    scenes = {
        "kirsch 16k": mf.scenes.kirsch(n=16000),
        "lame_sphere 5k": mf.scenes.lame_sphere(n=5000),
        "impulse_bar 2k": mf.scenes.impulse_bar(n=2000),
        "annulus 2k": mf.scenes.annulus(n=2000),
    }
    for name, sc in scenes.items():
        ts = [sc.discretize().timings["neighbours"] for _ in range(3)]
        print(f"{name}: neighbours {np.median(ts):.3f} s")
    from scipy.spatial import cKDTree

    for n in (16000, 100000):  # the bare query at order 4's k = 37: 2k wide or k + k/4
        p = np.asarray(mf.scenes.kirsch(n=n).problem.cloud.points)
        tree = cKDTree(p)
        for kq, workers in ((74, 1), (46, 1), (46, -1)):
            ts = []
            for _ in range(5):
                t0 = time.perf_counter()
                tree.query(p, k=kq, workers=workers)
                ts.append(time.perf_counter() - t0)
            print(f"Kirsch {n}: cKDTree.query k = {kq}, workers {workers}: {np.median(ts):.3f} s")


def _dumped(name):
    """A matrix saved by ``benchmarks/solvers.py dump`` (``MFPM_SOLVER_MATS``, default /tmp)."""
    import os

    import scipy.sparse as sp

    mats = os.environ.get("MFPM_SOLVER_MATS", "/tmp/mfpm_solver_mats")
    return sp.load_npz(os.path.join(mats, name + ".npz")).tocsr()


def pardiso_orderings():
    """Fill and phase 11 / 22 seconds of a fresh PARDISO factor for ordering and
    scaling/matching settings (iparm overrides at phase 11), medians of 3."""
    from mfpm_jax._linsolve import _pardiso

    A = _dumped(sys.argv[2] if len(sys.argv) > 2 else "kirsch-16000")
    b = np.random.default_rng(0).standard_normal(A.shape[0])
    real = _pardiso._Handle.call
    variants = {
        "METIS (the library's)": {},
        "minimum degree": {1: 0},
        "parallel METIS": {1: 3},
        "METIS, no scaling or matching": {10: 0, 12: 0},
    }
    for label, setting in variants.items():
        times = {11: [], 22: []}

        def call(h, phase, mnum, a, perm, ip, *r, _s=setting, _t=times, **k):
            if phase == 11:
                for i, v in _s.items():
                    ip[i] = v
            t0 = time.perf_counter()
            err = real(h, phase, mnum, a, perm, ip, *r, **k)
            if phase in _t:
                _t[phase].append(time.perf_counter() - t0)
            return err

        _pardiso._Handle.call = call
        for _ in range(3):
            f = _pardiso.PardisoFactor(A)
            res = np.linalg.norm(A @ f.solve(b) - b) / np.linalg.norm(b)
            fill = f.fill
            f.close()
        _pardiso._Handle.call = real
        print(
            f"{label}: fill {fill:.2f}, phase 11 {np.median(times[11]):.3f} s, phase 22 "
            f"{np.median(times[22]):.3f} s, residual {res:.1e}"
        )


def pardiso_memory():
    """Resident memory as two factors of one pattern (the second on the first's analysis)
    are made and closed, and the analysis is dropped."""
    from mfpm_jax._linsolve import _pardiso

    def rss():
        with open("/proc/self/status") as fh:
            return int(fh.read().split("VmRSS:")[1].split()[0]) / 1024

    A = _dumped(sys.argv[2] if len(sys.argv) > 2 else "kirsch-16000")
    o = _pardiso.Ordering()
    print(f"start {rss():.0f} MB")
    f = _pardiso.PardisoFactor(A, o)
    print(f"first factor {rss():.0f} MB (PARDISO counts {f.nbytes / 2**20:.0f} MB)")
    g = _pardiso.PardisoFactor(A * 1.01, o)
    print(f"second factor, shared analysis {g.reused_analysis}: {rss():.0f} MB")
    f.close()
    print(f"first closed {rss():.0f} MB")
    g.close()
    print(f"second closed, analysis kept {rss():.0f} MB")
    o.drop_analysis()
    print(f"analysis dropped {rss():.0f} MB")


def mixed_precision():
    """Kirsch ``run(order=p)``: the warm solve (a fresh factor each run) with PARDISO's float64
    LU and with the mixed-precision one, alternated, medians of 3, and the errors of each."""
    from mfpm_jax._linsolve import _host

    jax.config.update("jax_enable_x64", True)
    sizes = [int(float(v)) for v in (sys.argv[2] if len(sys.argv) > 2 else "4000,16000").split(",")]
    order = int(sys.argv[3]) if len(sys.argv) > 3 else 4
    for n in sizes:
        sc, out = mf.scenes.kirsch(n=n), {}
        for _ in range(3):
            for mode, limit in (("float64", 10**12), ("mixed", 0)):
                _host.MIXED_MIN_DOFS = limit
                for _ in range(2):  # the second run: no compile, no cached factor
                    r = sc.run(order=order)
                    r["_disc"].structure.solver.clear()
                e = r["errors"]
                out.setdefault(mode, []).append(
                    (r["timings"]["solve"], e["sif_error"], e["displacement_l2"])
                )
        t = {m: float(np.median([v[0] for v in rows])) for m, rows in out.items()}
        for m, rows in out.items():
            print(
                f"N {r['n_particles']} order {order} {m:7s}: warm solve {t[m]:.3f} s "
                f"(runs {[round(v[0], 3) for v in rows]}), sif_error {rows[0][1]:.10e}, "
                f"displacement_l2 {rows[0][2]:.10e}"
            )
        print(f"  float64 / mixed = {t['float64'] / t['mixed']:.2f}")


def fem_mixed():
    """``fem_kirsch.py``'s P2 graded solve with PARDISO's float64 Cholesky and with the
    float32 one refined in float64, alternated, medians of 3."""
    import os

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import fem_kirsch

    from mfpm_jax._linsolve import _pardiso as pardiso  # the package's: refinement needs it

    single = [False]

    def spd_solve(K, f, solver="auto"):
        fac = pardiso.PardisoFactor(K, spd=True, single=single[0])
        try:
            return fac.solve(f), f"PARDISO Cholesky, {fac.precision}"
        finally:
            fac.close()

    fem_kirsch.spd_solve = spd_solve
    sizes = [
        int(float(v)) for v in (sys.argv[2] if len(sys.argv) > 2 else "13000,53000").split(",")
    ]
    for n in sizes:
        out = {}
        for _ in range(3):
            for s in (False, True):
                single[0] = s
                r = fem_kirsch.solve_kirsch_fem(n, order=2, graded=True)
                out.setdefault(s, []).append((r["timings"]["solve"], r["timings"]["total"]))
        for s, rows in out.items():
            ts, tt = np.median(rows, axis=0)
            print(
                f"P2 graded {r['n_dofs']} dofs, {'mixed' if s else 'float64'}: solve {ts:.4f} s, "
                f"total {tt:.4f} s, sif_error {r['sif_error']:.4e}"
            )


def incompressible():
    """Kirsch (order 4) in plane strain with nu towards 0.5: which solves the mixed-precision
    factor refines, and from which nu its refinement stalls and the pattern goes float64."""
    jax.config.update("jax_enable_x64", True)
    n = int(float(sys.argv[2])) if len(sys.argv) > 2 else 4000
    p = mf.scenes.kirsch(n=n).problem
    strain = mf.Material(E=1e5, nu=0.3, plane="strain")
    disc = mf.discretize(mf.Problem(p.cloud, strain, p.bcs), weights="kernel", order=4)
    host = disc.structure.solver
    for nu in (0.3, 0.45, 0.49, 0.495, 0.499, 0.4999):
        host.clear()
        host.mixed = None  # by size, as a fresh discretisation has it
        t0 = time.perf_counter()
        u = np.asarray(
            mf.solve_static(disc, material=mf.Material(E=1e5, nu=nu, plane="strain")).displacement
        )
        print(
            f"N {disc.n} nu {nu}: solve {time.perf_counter() - t0:.3f} s, "
            f"{'float64 after a stalled refinement' if host.mixed is False else 'mixed'}, "
            f"finite {bool(np.isfinite(u).all())}"
        )


def pattern():
    """``build_pattern``'s direct CSR placement against the general sorted-COO path
    (``_general_pattern``, the method before it), on Kirsch order 4 and the Lame sphere:
    alone on a warm heap, and as the ``assemble`` stage of ``scene.run()`` (timing=False),
    where the solves between runs leave the arrays to fresh memory. Medians of 5,
    alternated; wall and system seconds of the call."""
    import resource

    from mfpm_jax import _assembly, _discretize

    jax.config.update("jax_enable_x64", True)
    sizes = [int(float(v)) for v in (sys.argv[2] if len(sys.argv) > 2 else "16000").split(",")]
    direct = _assembly.build_pattern

    def timed(f, *a):
        """``(result, (wall s, system s))`` of one call."""
        r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
        out = f(*a)
        r1 = resource.getrusage(resource.RUSAGE_SELF)
        return out, (time.perf_counter() - t0, r1.ru_stime - r0.ru_stime)

    for make in (mf.scenes.kirsch, mf.scenes.lame_sphere):
        for n in sizes if make is mf.scenes.kirsch else [s // 4 for s in sizes]:
            scene = make(n)
            st = scene.discretize().structure
            a = (st.neighbours.astype(np.int64), st.mask, st.plan, st.dim)
            idx = st.pattern.indices.dtype  # the general path's index type, as build_pattern's
            general = lambda *b: _assembly._general_pattern(*b, idx)
            alone, in_run = {}, {}
            for _ in range(5):
                for name, f in (("direct", direct), ("general", general)):
                    alone.setdefault(name, []).append(timed(f, *a)[1])
                    seen = []

                    def spy(*b, f=f, seen=seen):
                        out, t = timed(f, *b)
                        seen.append(t)
                        return out

                    _discretize.build_pattern = spy
                    try:
                        scene.run(timing=False)
                    finally:
                        _discretize.build_pattern = direct
                    in_run.setdefault(name, []).append(seen[0])
            for name in ("direct", "general"):
                (wa, sa), (wr, sr) = np.median(alone[name], 0), np.median(in_run[name], 0)
                print(
                    f"{scene.name} N {st.n} nnz {st.pattern.nnz} {name:8s}: alone {wa:.4f} s "
                    f"(sys {sa:.4f}), in run() {wr:.4f} s (sys {sr:.4f})"
                )


def sif_rate():
    """Kirsch order 4: the solution's hole-edge errors against those of the stress stencils
    alone (``mf.stress`` of the exact displacement sampled at the particles), with the
    float64 and the mixed-precision factor, and the local orders between sizes (h ~ N^-1/2)."""
    from mfpm_jax.scenes import _exact
    from mfpm_jax.scenes.exact import KIRSCH

    jax.config.update("jax_enable_x64", True)
    sizes = [int(float(v)) for v in (sys.argv[2] if len(sys.argv) > 2 else "4000,16000").split(",")]
    keys = ("sif_error", "hole_stress_max", "displacement_l2")
    rows = []
    for n in sizes:
        scene = mf.scenes.kirsch(n)
        out = {}
        for mixed in (True, False):
            disc = scene.discretize()
            disc.structure.solver.mixed = mixed
            out[mixed] = scene.errors(disc, mf.solve_static(disc)).errors
        ue = _exact.kirsch_displacement(
            disc.points, KIRSCH["E"], KIRSCH["nu"], KIRSCH["sigma0"], KIRSCH["a"], "stress"
        )
        stencil = scene.errors(disc, mf.StaticSolution(ue, mf.stress(disc, ue))).errors
        rows.append((disc.n, out[True], stencil))
        print(
            f"N {disc.n}: solution "
            + ", ".join(f"{k} {out[True][k]:.3e}" for k in keys)
            + " | float64 factor "
            + ", ".join(f"{out[False][k]:.3e}" for k in keys)
            + " | stencils alone "
            + ", ".join(f"{k} {stencil[k]:.3e}" for k in keys[:2])
        )
    for (n0, a0, s0), (n1, a1, s1) in zip(rows, rows[1:]):
        order = lambda e0, e1: 2 * np.log(e0 / e1) / np.log(n1 / n0)
        print(
            f"{n0} -> {n1}: solution "
            + ", ".join(f"{k} {order(a0[k], a1[k]):.2f}" for k in keys)
            + " | stencils alone "
            + ", ".join(f"{k} {order(s0[k], s1[k]):.2f}" for k in keys[:2])
        )


def reruns():
    """A scene's ``run(timing=False)`` three times in one process, each with a discretisation
    of its own (as a notebook re-running a cell does): seconds and XLA compiles per run."""
    jax.config.update("jax_enable_x64", True)
    compiles = []

    def listen(event, duration, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(duration)

    jax.monitoring.register_event_duration_secs_listener(listen)
    for spec in sys.argv[2:] or ["kirsch:7000", "impulse_bar:600"]:
        name, n = spec.split(":")
        scene = getattr(mf.scenes, name)(n=int(n))
        row = []
        for _ in range(3):
            del compiles[:]
            t = time.perf_counter()
            scene.run(timing=False)
            row.append(f"{time.perf_counter() - t:.2f} s ({len(compiles)} compiles)")
        print(f"{spec}: " + " / ".join(row), flush=True)


def radial_orders():
    """Kirsch errors and fitted orders (h ~ N^-1/2) for the radial spacing exponents 1 and
    1.25 at Taylor orders 4 and 2, five sizes each (``run(order=..., timing=False)``)."""
    jax.config.update("jax_enable_x64", True)
    ns = [1000, 2000, 4000, 8000, 16000]
    keys = ("sif_error", "hole_stress_max", "displacement_l2")
    for order in (4, 2):
        for g in (1.0, 1.25):
            reps = [
                mf.scenes.kirsch(n, radial_exponent=g).run(order=order, timing=False) for n in ns
            ]
            h = np.array([r.n_particles for r in reps], float) ** -0.5
            errs = {k: np.array([r.errors[k] for r in reps]) for k in keys}
            fit = {k: np.polyfit(np.log(h), np.log(e), 1)[0] for k, e in errs.items()}
            last4 = {k: np.polyfit(np.log(h[1:]), np.log(e[1:]), 1)[0] for k, e in errs.items()}
            print(f"order {order}, g = {g}:")
            for r in reps:
                print(
                    f"  N {r.n_particles:6d}  " + "  ".join(f"{k} {r.errors[k]:.2e}" for k in keys)
                )
            print(
                "  fitted (all / last 4): "
                + ", ".join(f"{k} {fit[k]:.2f} / {last4[k]:.2f}" for k in keys),
                flush=True,
            )


def critical_dt_again():
    """The impulse bar's ``discretize`` and ``critical_dt``, twice in one process (a notebook
    cell run again): seconds of each."""
    jax.config.update("jax_enable_x64", True)
    scene = mf.scenes.impulse_bar(n=int(float(sys.argv[2])) if len(sys.argv) > 2 else 100000)
    for i in range(2):
        t0 = time.perf_counter()
        disc = scene.discretize()
        t1 = time.perf_counter()
        dt = mf.critical_dt(disc)
        t2 = time.perf_counter()
        print(f"run {i + 1}: discretize {t1 - t0:.2f} s, critical_dt {t2 - t1:.2f} s ({dt:.6e})")


def order4_k():
    """Kirsch at order 4 with other stencil sizes (k inside / k on and next to the boundary):
    errors, nonzeros per row, grown stencils and the warm stages of a second ``run()`` (as
    ``statics.py`` sums them), then the warm time to SIF 1e-4 and to hole_stress_max 1e-3,
    log-interpolated between sizes. ``argv``: ``k_in/k_b`` pairs, e.g. ``30/37 25/33``."""
    import statistics

    from statics import time_to_error  # the work-precision benchmark's interpolation

    from mfpm_jax import _stencils

    jax.config.update("jax_enable_x64", True)
    pairs = [tuple(map(int, a.split("/"))) for a in sys.argv[2:]] or [(30, 37), (25, 33)]
    ns, default = (2000, 4000, 8000), _stencils.STENCIL_K[2, 4]
    stages = ("neighbours", "volumes", "assemble", "operators", "solve")

    try:
        for g in (1.0, 1.25):
            for pair in pairs:
                _stencils.STENCIL_K[2, 4] = pair
                rows = []
                for n in ns:
                    scene = mf.scenes.kirsch(n, radial_exponent=g)
                    scene.run(order=4)  # compiles this shape
                    warm = []
                    for _ in range(3):
                        r = scene.run(order=4)
                        warm.append(sum(r.timings[s] for s in stages))
                        disc = r.disc
                        r.disc.structure.solver.clear()
                    q = disc.stencil_quality()
                    nnz = disc.structure.pattern.nnz / (2 * disc.n)
                    rows.append((r, statistics.median(warm), nnz, q["grown"]))
                    print(
                        f"g {g:g} k {pair[0]}/{pair[1]} N {r.n_particles:6d} "
                        f"sif {r.errors['sif_error']:.2e} hole {r.errors['hole_stress_max']:.2e} "
                        f"u {r.errors['displacement_l2']:.2e} nnz/row {nnz:.1f} grown {q['grown']} "
                        f"warm {statistics.median(warm):.3f} s",
                        flush=True,
                    )
                ts = [w for _, w, _, _ in rows]
                sif = time_to_error(ts, [r.errors["sif_error"] for r, *_ in rows], 1e-4)
                hole = time_to_error(ts, [r.errors["hole_stress_max"] for r, *_ in rows], 1e-3)
                print(f"  -> time to SIF 1e-4 {sif:.3f} s, to hole_stress_max 1e-3 {hole:.3f} s")
    finally:
        _stencils.STENCIL_K[2, 4] = default


def system_values():
    """The static system's jitted program (CSR values, row equilibration, right-hand side) at
    Kirsch order 4, g = 1.25, alternated in one process, medians of 15 calls each: the
    library's (the blocks scaled by their row maxima, then one gather into CSR order) against
    the same gather with the rows scaled afterwards by a scatter-max over an nnz-long row
    index ("gather, row-max"), and the general pattern's scatter-add of the same entries.
    ``argv``: sizes (default 5500,16000)."""
    import dataclasses
    import functools
    import statistics

    import jax.numpy as jnp

    from mfpm_jax import _assembly, _solve

    jax.config.update("jax_enable_x64", True)

    def program(structure, pattern, system):
        st = dataclasses.replace(structure, pattern=pattern)
        arrays = {name: getattr(pattern, name) for name in _solve._PATTERN_ARRAYS}
        run = jax.jit(lambda d2, d1, lam, mu, f, arrays: system(st, arrays, d2, d1, lam, mu, f)[:2])
        return functools.partial(run, arrays=arrays)

    def row_max(structure, arrays, d2, d1, lam, mu, f):  # the rows scaled after the gather
        pattern = dataclasses.replace(structure.pattern, **arrays)
        data = _assembly.matrix_values(pattern, structure.plan, d2, d1, lam, mu, structure.dim)
        rows = pattern.row_ids
        r = jax.lax.stop_gradient(jax.ops.segment_max(jnp.abs(data), rows, f.shape[0]))
        return data / r[rows], f / r

    sizes = [int(v) for v in (sys.argv[2] if len(sys.argv) > 2 else "5500,16000").split(",")]
    for n in sizes:
        disc = mf.scenes.kirsch(n=n, radial_exponent=1.25).discretize(order=4)
        st = disc.structure
        general = _assembly._general_pattern(
            st.neighbours.astype(np.int64), st.mask, st.plan, st.dim, st.pattern.indices.dtype
        )
        lam, mu = _solve._lame(disc.problem.material, disc.dim, disc.points.dtype)
        f = _solve.assemble_rhs(disc, *_solve.resolve(disc, None, None, None)[1:], 0.0)
        with_rows = dataclasses.replace(st.pattern, _row_ids=st.pattern.row_ids)
        runs = {
            "gather": program(st, st.pattern, _solve._equilibrated),
            "gather, row-max": program(st, with_rows, row_max),
            "scatter-add": program(st, general, _solve._equilibrated),
        }
        out = {
            k: jax.block_until_ready(run(disc.d2, disc.d1, lam, mu, f)) for k, run in runs.items()
        }
        same = np.array_equal(np.asarray(out["gather"][0]), np.asarray(out["scatter-add"][0]))
        near = max(
            float(np.max(np.abs(np.asarray(a) - np.asarray(b)) / np.max(np.abs(np.asarray(a)))))
            for a, b in zip(out["gather"], out["gather, row-max"])
        )
        ts = {k: [] for k in runs}
        for _ in range(15):
            for k, run in runs.items():
                t0 = time.perf_counter()
                jax.block_until_ready(run(disc.d2, disc.d1, lam, mu, f))
                ts[k].append(time.perf_counter() - t0)
        med = {k: statistics.median(v) for k, v in ts.items()}
        print(
            f"Kirsch N = {disc.n}, nnz {st.pattern.nnz}: "
            + ", ".join(f"{k} {1e3 * v:.2f} ms" for k, v in med.items())
            + f" (against gather: {med['gather, row-max'] / med['gather']:.2f}x, "
            + f"{med['scatter-add'] / med['gather']:.2f}x; scatter-add's values equal: {same}, "
            + f"row-max's within {near:.1e})",
            flush=True,
        )


def condensed_build():
    """The dynamics' condensed-block build (``_condense.condensed_arrays``, which ``simulate``'s
    prepare, ``critical_dt`` and the spectra run) on the 2D traction bar of the dynamics
    benchmark (k = 9, kernel weights): compile time, its serialized executable's size (what
    JAX's persistent cache stores), and the warm call, median of 5. ``argv``: sizes (default
    100000,1000000)."""
    import statistics

    from jax.experimental.serialize_executable import serialize

    from mfpm_jax import _condense

    jax.config.update("jax_enable_x64", True)
    sizes = [int(float(v)) for v in (sys.argv[2] if len(sys.argv) > 2 else "1e5,1e6").split(",")]
    for n in sizes:
        disc = mf.discretize(mf.scenes.impulse_bar(n=n).problem, k=9, weights="kernel")
        st = disc.structure
        lam, mu = disc.problem.material.lame(disc.dim)
        build = _condense._builder(st, "auto")
        t0 = time.perf_counter()
        compiled = build.lower(disc.d2, disc.d1, lam, mu).compile()
        t_compile = time.perf_counter() - t0
        size = len(serialize(compiled)[0]) / 1e6
        ts = []
        for _ in range(6):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(disc.d2, disc.d1, lam, mu))
            ts.append(time.perf_counter() - t0)
        print(
            f"bar N = {disc.n}, nnz {st.pattern.nnz}, boundary dofs "
            f"{len(_condense.blocks(st).B)}: compile {t_compile:.2f} s, executable "
            f"{size:.1f} MB, warm {1e3 * statistics.median(ts[1:]):.1f} ms",
            flush=True,
        )


def condensed_force():
    """The condensed operator as ARPACK calls it (``_spectral._apply_kernel``: one jitted call
    per matvec, device arrays in and out) on the 2D traction bar of the dynamics benchmark
    (k = 9), with the interior force in one pass and by row blocks
    (``condensed_apply(blocked=True)`` past its size threshold, forced here), alternated in
    one process, medians of 15 calls each. ``argv``: sizes (default 100000,1000000)."""
    import statistics

    import jax.numpy as jnp

    from mfpm_jax import _condense

    jax.config.update("jax_enable_x64", True)
    sizes = [int(float(v)) for v in (sys.argv[2] if len(sys.argv) > 2 else "1e5,1e6").split(",")]
    for n in sizes:
        disc = mf.discretize(mf.scenes.impulse_bar(n=n).problem, k=9)
        st = disc.structure
        lam, mu = disc.problem.material.lame(disc.dim)
        arr = _condense.condensed_arrays(st, disc.d2, disc.d1, lam, mu)
        bl = _condense.blocks(st)
        nB = len(bl.B)
        v = jnp.asarray(np.random.default_rng(0).standard_normal(len(bl.I)))

        def program(blocked):
            @jax.jit
            def apply(arr, s_I):
                boundary, force = _condense.condensed_apply(st, arr, blocked=blocked)
                return force(s_I, boundary(s_I, jnp.zeros((nB,), s_I.dtype))) / 2.0

            return apply

        saved = _condense.FORCE_ONE_PASS_BYTES
        _condense.FORCE_ONE_PASS_BYTES = 0  # blocks at any size in this probe
        try:
            runs = {"one pass": program(False), "blocks": program(True)}
            out = {k: jax.block_until_ready(f(arr, v)) for k, f in runs.items()}
        finally:
            _condense.FORCE_ONE_PASS_BYTES = saved
        same = float(jnp.max(jnp.abs(out["one pass"] - out["blocks"])))
        ts = {k: [] for k in runs}
        for _ in range(15):
            for k, f in runs.items():
                t0 = time.perf_counter()
                jax.block_until_ready(f(arr, v))
                ts[k].append(time.perf_counter() - t0)
        med = {k: statistics.median(t) for k, t in ts.items()}
        temp = bl.nav_idx.size * disc.dim * 8 / 2**20
        print(
            f"bar N = {disc.n} (one-pass temporary {temp:.0f} MiB): "
            + ", ".join(f"{k} {1e3 * t:.1f} ms" for k, t in med.items())
            + f" (one pass / blocks {med['one pass'] / med['blocks']:.2f}x; max difference "
            f"{same:.1e})",
            flush=True,
        )


if __name__ == "__main__":
    probes = {
        "annulus_order": annulus_order,
        "float32": float32,
        "kirsch_float32": kirsch_float32,
        "arpack": arpack,
        "first_call": first_call,
        "caughey_cost": caughey_cost,
        "alpha_thresholds": alpha_thresholds,
        "force_layout": force_layout,
        "callback_cost": callback_cost,
        "splu_ordering": splu_ordering,
        "solver_3d": solver_3d,
        "boundary_gmres": boundary_gmres,
        "annulus_spectra": annulus_spectra,
        "warm_resolve": warm_resolve,
        "neighbours_cost": neighbours_cost,
        "pardiso_orderings": pardiso_orderings,
        "pardiso_memory": pardiso_memory,
        "mixed_precision": mixed_precision,
        "fem_mixed": fem_mixed,
        "incompressible": incompressible,
        "pattern": pattern,
        "sif_rate": sif_rate,
        "reruns": reruns,
        "radial_orders": radial_orders,
        "critical_dt_again": critical_dt_again,
        "order4_k": order4_k,
        "system_values": system_values,
        "condensed_build": condensed_build,
        "condensed_force": condensed_force,
    }
    probes[sys.argv[1] if len(sys.argv) > 1 else "float32"]()
