"""Dynamics benchmark: per-step cost of ``mf.simulate`` vs a scipy.sparse loop, and work-precision.

1. Per-step time of the condensed leapfrog (``mf.simulate``) on the impulse bar (2D, k = 9; 3D,
   k = 19) over N, fixed dt = 0.5 * critical_dt (computed once per discretisation; simulate
   needs it anyway for its stability check), ``save_every = n_steps`` and a scalar observer, so
   (almost) nothing is stored. Each configuration is called once to compile, then 3 timed warm
   calls with identical arguments; medians. Two step counts (n1, n2) are run so that the fixed
   per-call cost (eager operator build, the load's displacement scale, the first accel) cancels:
   ``marginal = (T(n2) - T(n1)) / (n2 - n1)`` is the reported time/step.
2. Baseline: the same condensed update as a plain Python loop over scipy CSR blocks K_II, K_IB,
   K_BI, K_BB (from ``matrix_values`` and ``blocks``), K_BB factored once by ``splu``; the
   boundary vector g(t) = s(t) g_peak is included (one axpy), as in mfpm.
3. A "displacement" variant (all bar boundaries ``Displacement(0)``): K_BB is block-local, so no
   host callback happens; the difference to the traction bar is the callback's share.
4. Bytes per step (ELL values + indices of K_II, K_IB, K_BI, the gathered vector reads, the state
   vectors) against the copy bandwidth of a large numpy array measured in the same run.
5. Work-precision: ``impulse_bar`` (stress_max, stress_l2, t_end = 3) and ``annulus``
   (displacement_l2, t_end = 1) at n = 500 .. 4000; wall = warm discretize + warm simulate.

    python benchmarks/dynamics.py --skip-wp  # per-step sweep -> results/dynamics.csv
    python benchmarks/dynamics.py --only-wp  # work-precision -> results/dynamics_wp.csv + png
    python benchmarks/dynamics.py            # both (-> dynamics.csv)
    python benchmarks/dynamics.py --boundary 100000:200  # K_BB recovery -> dynamics_boundary.csv
    python benchmarks/dynamics.py --quick    # < 1 min smoke run
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.sparse as sp  # noqa: E402
import scipy.sparse.linalg as spla  # noqa: E402

import mfpm_jax as mf  # noqa: E402
from mfpm_jax._assembly import matrix_values  # noqa: E402
from mfpm_jax._condense import blocks  # noqa: E402
from mfpm_jax._solve import boundary_rhs  # noqa: E402
from mfpm_jax.scenes._base import simulate_scene  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")
FIELDS = [
    "kind",
    "scene",
    "dim",
    "bc",
    "n_req",
    "n",
    "nI",
    "nB",
    "n_steps",
    "dt",
    "t_step_mfpm",
    "t_step_mfpm_raw",
    "t_step_scipy",
    "ratio",
    "particle_steps_per_s",
    "bytes_step",
    "eff_bw",
    "copy_bw",
    "t_discretize",
    "t_critical_dt",
    "t_compile",
    "err_stress_max",
    "err_stress_l2",
    "err_disp_l2",
    "wall_warm",
    "wall_cold",
]


def med(f, reps=3):
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def copy_bandwidth():
    a = np.ones(64 * 2**20 // 8 * 4)  # 256 MiB
    b = np.empty_like(a)
    t = med(lambda: np.copyto(b, a), 5)
    return 2 * a.nbytes / t  # read + write


def bar_problem(scene, n, bc):
    sc = scene(n=n)
    prob = sc.problem
    if bc == "displacement":
        prob = mf.Problem(prob.cloud, prob.material, {t: mf.Displacement(0.0) for t in (1, 2, 3)})
    return prob


def scipy_blocks(disc):
    mat, dim = disc.problem.material, disc.dim
    lam, mu = mat.lame(dim)
    data = np.asarray(
        matrix_values(disc.structure.pattern, disc.plan, disc.d2, disc.d1, lam, mu, dim)
    )
    p = disc.structure.pattern
    K = sp.csr_matrix((data, p.indices, p.indptr), shape=p.shape)
    bl = blocks(disc.structure)
    I, B = bl.I, bl.B
    KI, KB = K[I], K[B]
    return (
        KI[:, I].tocsr(),
        KI[:, B].tocsr(),
        KB[:, I].tocsr(),
        KB[:, B].tocsc(),
        bl,
        float(mat.rho),
    )


def scipy_loop(disc, dt, n_steps):
    KII, KIB, KBI, KBB, bl, rho = scipy_blocks(disc)
    lu = spla.splu(KBB, permc_spec="COLAMD")
    plan, dim = disc.plan, disc.dim
    locmap = np.empty(disc.n * dim, np.int64)
    locmap[bl.B] = np.arange(len(bl.B))
    g_peak = np.zeros(len(bl.B))
    gT, gV = boundary_rhs(disc, disc.problem.bcs, 0.3)
    g_peak[locmap[plan.t_particle * dim + plan.t_slot]] = np.asarray(gT)
    g_peak[locmap[plan.v_particle * dim + plan.v_slot]] = np.asarray(gV)
    c = dt * dt / rho

    def run():
        s_prev = np.zeros(len(bl.I))
        s = np.zeros(len(bl.I))
        for k in range(n_steps):
            t = k * dt
            amp = math.exp(-(((t - 0.3) / 0.1) ** 2))  # a cheap scalar load history
            sB = lu.solve(amp * g_peak - KBI @ s)
            f = KII @ s + KIB @ sB
            s_prev, s = s, 2 * s - s_prev + c * f
        return s

    return run, (KII, KIB, KBI, KBB, lu)


def ell_bytes(disc):
    """Bytes a plain step reads and writes: the Navier blocks (8 B per entry), one int32
    neighbour index and one gathered dim-vector per interior slot, K_BI's padded rows (value,
    int32 column, gathered entry) and the state vectors."""
    bl = blocks(disc.structure)
    nIp, K = bl.nav_idx.shape
    dim = disc.dim
    tot = nIp * K * (dim * dim * 8 + 4 + dim * 8)
    tot += bl.ell["BI"][0].size * (8 + 4 + 8)
    nI, nB = len(bl.I), len(bl.B)
    tot += 8 * (3 * nI + 2 * nB)  # s_prev, s_cur read, s_next written; g, s_B
    return tot


def time_mfpm(disc, dt, n1, n2):
    """Median warm times of the compiled chunk (the jitted leapfrog scan) for n1 and n2 steps.

    The run is prepared as ``simulate`` prepares it (``_prepare.prepare``, once per step
    count), and the cached jitted chunk (``_driver.kernels``) is then called directly, so the
    fixed host work of each ``simulate`` call (operator build, displacement scale) is
    excluded; the marginal (T2 - T1) / (n2 - n1) cancels what remains per call. Also returns
    the whole warm ``simulate`` call time / n2 ("raw").
    """
    from mfpm_jax._driver import kernels
    from mfpm_jax._prepare import plan_steps, prepare, split_static
    from mfpm_jax._stabilize import as_stabilization
    from mfpm_jax._step import start

    obs = lambda t, u: u[0, 0]  # noqa: E731  store (almost) nothing
    mat = disc.problem.material

    def chunk_for(n):
        t0 = time.perf_counter()
        tr = mf.simulate(
            disc, n * dt, dt=dt, save_every=n, observe=obs, throw=False, stabilization=None
        )
        jax.block_until_ready(tr.observed)
        tc = time.perf_counter() - t0
        plan = plan_steps(disc, mat, as_stabilization(None), n * dt, dt, n, 10**9)
        prep = prepare(disc, mat, plan, n, True, jnp.inf)
        arrays, static = split_static((disc.problem.bcs, disc.problem.body_force))
        K = kernels(static, obs, prep.static, jit=True)
        z = jnp.zeros((len(blocks(disc.structure).I),), disc.points.dtype)
        state = jax.jit(lambda p, a: start(p, _loads(static, a), z, z))(prep, arrays)
        return (lambda: jax.block_until_ready(K.chunk(prep, state, arrays, 1))), tc, tr

    f1, c1, _ = chunk_for(n1)
    f2, c2, _ = chunk_for(n2)
    f1(), f2()
    T1, T2 = med(f1), med(f2)
    raw = med(
        lambda: jax.block_until_ready(
            mf.simulate(
                disc, n2 * dt, dt=dt, save_every=n2, observe=obs, throw=False, stabilization=None
            ).observed
        ),
        1,
    )
    return (T2 - T1) / (n2 - n1), raw / n2, c1 + c2


def _loads(static, arrays):
    from mfpm_jax._driver import _loads as loads

    return loads(static, arrays)


def per_step(rows, scene, dim, n, bc, n2, bw, do_scipy=True):
    n1 = max(1, n2 // 4)
    t0 = time.perf_counter()
    # "<bc>-interior": the same boundaries with interior-only boundary stencils
    stencils = "interior" if bc.endswith("-interior") else "all"
    prob = bar_problem(scene, n, bc.removesuffix("-interior"))
    disc = mf.discretize(prob, k=9 if dim == 2 else 19, boundary_stencils=stencils)
    t_disc = time.perf_counter() - t0
    t0 = time.perf_counter()
    dt = 0.5 * mf.critical_dt(disc, stabilization=None)
    t_crit = time.perf_counter() - t0
    bl = blocks(disc.structure)
    step, raw, t_comp = time_mfpm(disc, dt, n1, n2)
    t_sc = ratio = float("nan")
    if do_scipy:
        run, _ = scipy_loop(disc, dt, n2)
        t_sc = med(run) / n2
        ratio = t_sc / step
    nbytes = ell_bytes(disc)
    r = {
        "kind": "step",
        "scene": scene.__name__,
        "dim": dim,
        "bc": bc,
        "n_req": n,
        "n": disc.n,
        "nI": len(bl.I),
        "nB": len(bl.B),
        "n_steps": n2,
        "dt": dt,
        "t_step_mfpm": step,
        "t_step_mfpm_raw": raw,
        "t_step_scipy": t_sc,
        "ratio": ratio,
        "particle_steps_per_s": disc.n / step,
        "bytes_step": nbytes,
        "eff_bw": nbytes / step,
        "copy_bw": bw,
        "t_discretize": t_disc,
        "t_critical_dt": t_crit,
        "t_compile": t_comp,
    }
    rows.append(r)
    print(
        f"{scene.__name__:15s} {bc:12s} N={disc.n:7d} step mfpm {step * 1e3:8.3f} ms "
        f"(raw {raw * 1e3:.3f}) scipy {t_sc * 1e3:8.3f} ms ratio {ratio:5.2f} "
        f"{disc.n / step:.3g} p-steps/s, {nbytes / step / 1e9:.2f} GB/s "
        f"[disc {t_disc:.1f}s crit {t_crit:.1f}s compile {t_comp:.1f}s]",
        flush=True,
    )
    return r


def work_precision(rows, name, n):
    scene = getattr(mf.scenes, name)(n=n)
    opts = scene.options()
    t0 = time.perf_counter()
    mf.discretize(scene.problem, k=opts["k"], weights=opts["weights"])
    t1 = time.perf_counter()
    disc = mf.discretize(scene.problem, k=opts["k"], weights=opts["weights"])  # warm kernels
    t2 = time.perf_counter()
    # the scene's observer is cached on disc, so the warm run reuses the compiled loop
    traj, scores = simulate_scene(scene, disc, opts)  # cold: ARPACK + compile
    jax.block_until_ready(traj.result)
    t3 = time.perf_counter()
    traj, scores = simulate_scene(scene, disc, opts)  # warm
    errors = scores.errors
    jax.block_until_ready(traj.result)
    t4 = time.perf_counter()
    r = {
        "kind": "wp",
        "scene": name,
        "dim": 2,
        "bc": "scene",
        "n_req": n,
        "n": disc.n,
        "n_steps": traj.n_steps,
        "dt": traj.dt,
        "t_discretize": t2 - t1,
        "err_stress_max": errors.get("stress_max"),
        "err_stress_l2": errors.get("stress_l2"),
        "err_disp_l2": errors.get("displacement_l2"),
        "wall_warm": (t2 - t1) + (t4 - t3),
        "wall_cold": (t1 - t0) + (t3 - t2),
    }
    rows.append(r)
    print(
        f"wp {name:12s} N={disc.n:6d} steps={traj.n_steps:5d} {errors} warm {r['wall_warm']:.2f}s"
        f" cold {r['wall_cold']:.2f}s",
        flush=True,
    )


def fit(x, y):
    return float(np.polyfit(np.log(x), np.log(y), 1)[0])


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    for name, keys, a in (
        ("impulse_bar", ("err_stress_max", "err_stress_l2"), ax[0]),
        ("annulus", ("err_disp_l2",), ax[1]),
    ):
        rr = [r for r in rows if r["kind"] == "wp" and r["scene"] == name]
        for k in keys:
            a.loglog([r["wall_warm"] for r in rr], [r[k] for r in rr], "o-", label=f"{k} (warm)")
            a.loglog(
                [r["wall_cold"] for r in rr],
                [r[k] for r in rr],
                "x--",
                alpha=0.5,
                label=f"{k} (cold)",
            )
        a.set_xlabel("wall time [s]")
        a.set_ylabel("relative error")
        a.set_title(name)
        a.legend(fontsize=8)
        a.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def boundary_rows(n, n2, path):
    """Per-step time of the 2D traction bar with each K_BB recovery (``boundary_solver``),
    undamped and with the default Caughey damping: marginal (T(n2) - T(n2 / 4)) / (3 n2 / 4)
    of whole warm ``simulate`` calls, medians of 3, all in one process."""
    obs = lambda t, u: u[0, 0]  # noqa: E731
    disc = mf.discretize(bar_problem(mf.scenes.impulse_bar, n, "traction"), k=9)
    nB = len(blocks(disc.structure).B)
    out = []
    for stab in (None, "caughey"):
        dt = 0.5 * mf.critical_dt(disc, stabilization=stab)
        for m in ("dense", "host", "gmres"):

            def run(k, m=m, dt=dt, stab=stab):
                tr = mf.simulate(
                    disc, k * dt, dt=dt, save_every=k, observe=obs, throw=False,
                    stabilization=stab, boundary_solver=m, check_stability="off",
                )  # fmt: skip
                return jax.block_until_ready(tr.observed)

            n1 = max(1, n2 // 4)
            run(n1), run(n2)  # compile both
            t1, t2 = med(lambda: run(n1)), med(lambda: run(n2))
            step = (t2 - t1) / (n2 - n1)
            r = {"n": disc.n, "nB": nB, "stabilization": str(stab), "boundary_solver": m,
                 "t_step_ms": 1e3 * step}  # fmt: skip
            out.append(r)
            print(r, flush=True)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, list(out[0]))
        w.writeheader()
        w.writerows(out)
    for stab in ("None", "caughey"):
        ref = next(r["t_step_ms"] for r in out if r["stabilization"] == stab and
                   r["boundary_solver"] == "host")  # fmt: skip
        for r in out:
            if r["stabilization"] == stab:
                print(f"{stab:8s} {r['boundary_solver']:6s} {r['t_step_ms']:8.3f} ms/step "
                      f"({r['t_step_ms'] / ref:.2f}x host)")  # fmt: skip


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--skip-wp", action="store_true")
    ap.add_argument("--only-wp", action="store_true")
    ap.add_argument("--wp-bar", type=int, nargs="*", help="bar resolutions (default 500..4000)")
    ap.add_argument("--wp-annulus", type=int, nargs="*", help="annulus resolutions")
    ap.add_argument(
        "--rows",
        nargs="*",
        default=None,
        metavar="DIM:N:STEPS[:BC]",
        help="per-step rows instead of the default sweep, e.g. 2:1000000:40 "
        "3:200000:40:traction (BC: traction or displacement, either with -interior for "
        "interior-only boundary stencils; traction and displacement if omitted)",
    )
    ap.add_argument(
        "--boundary",
        metavar="N:STEPS",
        help="only the K_BB recovery table (dense / host / gmres) of the 2D traction bar "
        "-> results/dynamics_boundary.csv",
    )
    args = ap.parse_args()
    os.makedirs(RESULTS, exist_ok=True)
    if args.boundary:
        n, st = (int(v) for v in args.boundary.split(":"))
        boundary_rows(n, st, os.path.join(RESULTS, "dynamics_boundary.csv"))
        return
    rows = []
    bw = copy_bandwidth()
    print(f"copy bandwidth {bw / 1e9:.2f} GB/s (read+write)", flush=True)
    if args.quick:
        cfg2, cfg3, wp_bar, wp_ann = [(1000, 400)], [], [500], []
    else:
        cfg2, cfg3 = [(1000, 2000), (10000, 600), (100000, 120)], [(1000, 1000), (10000, 200)]
        wp_bar, wp_ann = [500, 1000, 2000, 4000], [500, 1000, 2000, 4000]
    if args.rows is not None:
        spec = [r.split(":") for r in args.rows]
        cfg2 = [(int(n), int(st)) + tuple(bc) for d, n, st, *bc in spec if d == "2"]
        cfg3 = [(int(n), int(st)) + tuple(bc) for d, n, st, *bc in spec if d == "3"]
    if not args.only_wp:
        for scene, dim, cfg in (
            (mf.scenes.impulse_bar, 2, cfg2),
            (mf.scenes.impulse_bar_3d, 3, cfg3),
        ):
            for n, ns, *bcs in cfg:
                for bc in bcs or ("traction", "displacement"):
                    per_step(rows, scene, dim, n, bc, ns, bw)
        for dim in (2, 3):
            rr = [
                r for r in rows if r["kind"] == "step" and r["dim"] == dim and r["bc"] == "traction"
            ]
            if len(rr) > 1 and min(r["t_step_mfpm"] for r in rr) > 0:
                print(
                    f"{dim}D cost exponent (time/step ~ N^p): mfpm p = "
                    f"{fit([r['n'] for r in rr], [r['t_step_mfpm'] for r in rr]):.2f}, scipy p = "
                    f"{fit([r['n'] for r in rr], [r['t_step_scipy'] for r in rr]):.2f}"
                )
    if args.wp_bar is not None:
        wp_bar = args.wp_bar
    if args.wp_annulus is not None:
        wp_ann = args.wp_annulus
    if not args.skip_wp:
        for n in wp_bar:
            work_precision(rows, "impulse_bar", n)
            print("ROW", {k: rows[-1].get(k) for k in FIELDS if k in rows[-1]}, flush=True)
        for n in wp_ann:
            work_precision(rows, "annulus", n)
            print("ROW", {k: rows[-1].get(k) for k in FIELDS if k in rows[-1]}, flush=True)
        for name, keys in (
            ("impulse_bar", ("err_stress_max", "err_stress_l2")),
            ("annulus", ("err_disp_l2",)),
        ):
            rr = [r for r in rows if r["kind"] == "wp" and r["scene"] == name]
            h = np.asarray([r["n"] for r in rr], float) ** -0.5
            for k in keys:
                if len(rr) < 2:
                    continue
                print(
                    f"{name} {k}: order (vs h) {fit(h, [r[k] for r in rr]):.2f}, "
                    f"error ~ wall^{fit([r['wall_warm'] for r in rr], [r[k] for r in rr]):.2f}"
                )
        if not args.quick:
            plot(rows, os.path.join(RESULTS, "dynamics_work_precision.png"))
    suffix = "_quick" if args.quick else ("_wp" if args.only_wp else "")
    suffix = "_rows" if args.rows is not None else suffix
    with open(os.path.join(RESULTS, f"dynamics{suffix}.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in FIELDS})


if __name__ == "__main__":
    main()
