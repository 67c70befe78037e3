"""Static work-precision benchmark: MFPM (Kirsch plate, Lame sphere) vs a scikit-fem baseline.

Kirsch plate (2D, plane stress): ``mf.scenes.kirsch(n=N).run()`` with the scene defaults (radially
refined O-grid, k = 21, kernel weights), swept over N, against ``benchmarks/fem_kirsch.py``
(P2 graded, P2 uniform, P1 graded) over a matching range of unknowns.
Lame sphere (3D): ``mf.scenes.lame_sphere(n=N).run()`` (scene defaults: cube-sphere, k = 60,
kernel).

Every MFPM size is run twice on the same scene object in the same process:
* cold  = the first run's ``total`` (discretize incl. JIT compile of the weight kernel + first
  solve incl. its compile);
* warm  = neighbours + volumes + assemble + operators + solve of the *second* run (the kernels
  are cached for that shape, so ``operators`` excludes compile; ``solve`` is the warm re-solve:
  assembly values + LU factorisation + solve); with ``--repeats R``, the median of R such runs
  (and each FEM row the median of R solves).

Outputs (``benchmarks/results/``): ``statics.csv`` (all rows), ``kirsch_work_precision.png``,
``lame_work_precision.png``; fitted convergence orders and time-to-accuracy ratios on stdout.

    python benchmarks/statics.py            # full sweep
    python benchmarks/statics.py --quick    # < 1 min smoke run
    python benchmarks/statics.py --plot-only  # re-plot / re-analyse statics.csv
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
RESULTS = os.path.join(HERE, "results")
CSV_PATH = os.path.join(RESULTS, "statics.csv")

FIELDS = [
    "method",
    "scene",
    "n",
    "n_dofs",
    "sif_error",
    "hole_stress_max",
    "displacement_l2",
    "stress_l2",
    "t_cold",
    "t_warm",
    "t_neighbours",
    "t_volumes",
    "t_assemble",
    "t_operators_cold",
    "t_operators_warm",
    "t_solve",
    "t_compile",
    "t_fem_assemble",
    "t_fem_solve",
]

KIRSCH_N = [1000, 2000, 4000, 8000, 16000, 32000, 64000, 128000, 200000]
KIRSCH_N_QUICK = [1000, 2000]
KIRSCH_ORDERS = [2, 3, 4]
MFPM_METHODS = ["mfpm", "mfpm_o3", "mfpm_o4"]
LAME_N = [1700, 3300, 5600, 10000, 20000, 30000, 100000]
LAME_N_QUICK = [1000]
FEM_DOFS = [1000, 3000, 10000, 30000, 60000, 100000, 200000]
FEM_DOFS_QUICK = [1000, 3000]
FEM_METHODS = [("fem_p2_graded", 2, True), ("fem_p2_uniform", 2, False), ("fem_p1_graded", 1, True)]
SIZE_CAP_S = 240.0  # stop a sweep once one size takes longer than this
SINGLE_RUN = False  # --single-run: one scene.run() per size (memory; see _mfpm_row)
REPEATS = 1  # --repeats: warm runs per size (MFPM) and solves per size (FEM); the median kept


# -- csv -----------------------------------------------------------------------------------------


def load_rows():
    if not os.path.exists(CSV_PATH):
        return []
    with open(CSV_PATH, newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        for k in FIELDS[2:]:
            r[k] = float(r[k]) if r.get(k) not in (None, "") else float("nan")
    return rows


def save_rows(rows):
    os.makedirs(RESULTS, exist_ok=True)
    with open(CSV_PATH, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow(
                {
                    k: (f"{r[k]:.6g}" if isinstance(r.get(k), float) else r.get(k, ""))
                    for k in FIELDS
                }
            )


def upsert(rows, row):
    rows[:] = [
        r
        for r in rows
        if not (
            r["method"] == row["method"]
            and r["scene"] == row["scene"]
            and int(r["n"]) == int(row["n"])
        )
    ]
    rows.append(row)
    save_rows(rows)


# -- runs ----------------------------------------------------------------------------------------


def _method(order, radial=1.0):
    """CSV method name of an MFPM row: order 2 keeps the historical "mfpm"; a Kirsch radial
    spacing exponent other than the default 1 adds ``_g<exponent>``."""
    name = "mfpm" if order in (None, 2) else f"mfpm_o{order}"
    return name if radial == 1.0 else f"{name}_g{radial:g}"


def _mfpm_methods(rows):
    """The MFPM methods in ``rows``: the three orders first, then the radial variants."""
    extra = sorted({r["method"] for r in rows if r["method"].startswith("mfpm_")})
    return MFPM_METHODS + [m for m in extra if m not in MFPM_METHODS]


def _warm(t):
    return t["neighbours"] + t["volumes"] + t["assemble"] + t["operators"] + t["solve"]


def _mfpm_row(scene_name, scene, dim, order=None, radial=1.0):
    t0 = time.perf_counter()
    opts = {} if order is None else {"order": order}
    rep = scene.run(**opts)
    t1, e = rep["timings"], rep["errors"]
    rep["_disc"].structure.solver.clear()  # free the factors before the next discretisation
    n = int(rep["n_particles"])
    del rep
    if SINGLE_RUN:
        # One run: its own second solve (fresh values, no compile, no cached factor) is the
        # warm solve, and the operators' time includes their JIT, so "warm" is an upper bound.
        t2 = dict(t1)
    else:
        # REPEATS warm runs; the one with the median warm time gives every stage column
        runs = []
        for _ in range(REPEATS):
            rep2 = scene.run(**opts)
            runs.append(rep2["timings"])
            rep2["_disc"].structure.solver.clear()
            del rep2
        t2 = sorted(runs, key=_warm)[len(runs) // 2]
    warm = _warm(t2)
    nan = float("nan")
    row = {
        "method": _method(order, radial),
        "scene": scene_name,
        "n": float(n),
        "n_dofs": float(dim * n),
        "sif_error": float(e.get("sif_error", nan)),
        "hole_stress_max": float(e.get("hole_stress_max", nan)),
        "displacement_l2": float(e["displacement_l2"]),
        "stress_l2": float(e["stress_l2"]),
        "t_cold": float(t1["total"]),
        "t_warm": float(warm),
        "t_neighbours": float(t2["neighbours"]),
        "t_volumes": float(t2["volumes"]),
        "t_assemble": float(t2["assemble"]),
        "t_operators_cold": float(t1["operators"]),
        "t_operators_warm": float(t2["operators"]),
        "t_solve": float(t2["solve"]),
        "t_compile": float(t1["compile"]),
        "t_fem_assemble": nan,
        "t_fem_solve": nan,
    }
    return row, time.perf_counter() - t0  # wall of both runs


def _fmt_row(r):
    return (
        f"  {r['method']:15s} n={int(r['n']):7d} dofs={int(r['n_dofs']):7d} "
        f"sif={r['sif_error']:.3e} u_l2={r['displacement_l2']:.3e} "
        f"s_l2={r['stress_l2']:.3e} cold={r['t_cold']:.2f}s warm={r['t_warm']:.2f}s"
    )


def sweep_kirsch(rows, sizes, deadline, order=2, radial=1.0):
    import mfpm_jax as mf

    print(f"== Kirsch MFPM order {order} (kernel weights, O-grid, radial {radial:g})", flush=True)
    for n in sizes:
        if time.time() > deadline:
            print(f"  deadline reached, skipping N >= {n}", flush=True)
            break
        scene = mf.scenes.kirsch(n=n, radial_exponent=radial)
        row, wall = _mfpm_row("kirsch", scene, 2, order, radial)
        upsert(rows, row)
        print(_fmt_row(row) + f"  (size wall {wall:.1f}s)", flush=True)
        if wall > SIZE_CAP_S:
            print(f"  size took {wall:.0f}s > {SIZE_CAP_S:.0f}s: stopping the sweep", flush=True)
            break


def sweep_fem(rows, dofs, deadline):
    from fem_kirsch import solve_kirsch_fem

    print(
        "== Kirsch FEM (scikit-fem; solver: fem_kirsch.spd_solve, PARDISO Cholesky where it loads)",
        flush=True,
    )
    for name, order, graded in FEM_METHODS:
        for nd in dofs:
            if time.time() > deadline:
                print("  deadline reached", flush=True)
                return
            solves = [solve_kirsch_fem(nd, order=order, graded=graded) for _ in range(REPEATS)]
            r = sorted(solves, key=lambda x: x["timings"]["total"])[len(solves) // 2]
            tm = r["timings"]
            nan = float("nan")
            row = {
                "method": name,
                "scene": "kirsch",
                "n": float(r["n_dofs"]) / 2,
                "n_dofs": float(r["n_dofs"]),
                "sif_error": float(r["sif_error"]),
                "hole_stress_max": float(r["hole_stress_max"]),
                "displacement_l2": float(r["displacement_l2"]),
                "stress_l2": nan,
                "t_cold": float(tm["total"]),
                "t_warm": float(tm["total"]),
                "t_neighbours": nan,
                "t_volumes": nan,
                "t_assemble": nan,
                "t_operators_cold": nan,
                "t_operators_warm": nan,
                "t_solve": nan,
                "t_compile": nan,
                "t_fem_assemble": float(tm.get("assemble", nan)),
                "t_fem_solve": float(tm.get("solve", nan)),
            }
            upsert(rows, row)
            print(_fmt_row(row), flush=True)


def sweep_lame(rows, sizes, deadline, order=None):
    import mfpm_jax as mf

    print("== Lame sphere MFPM (scene defaults: cube-sphere layout, k = 60, kernel)", flush=True)
    for n in sizes:
        if time.time() > deadline:
            print(f"  deadline reached, skipping N >= {n}", flush=True)
            break
        row, wall = _mfpm_row("lame_sphere", mf.scenes.lame_sphere(n=n), 3, order)
        upsert(rows, row)
        print(_fmt_row(row) + f"  (size wall {wall:.1f}s)", flush=True)
        if wall > SIZE_CAP_S:
            print(f"  size took {wall:.0f}s > {SIZE_CAP_S:.0f}s: stopping the sweep", flush=True)
            break


# -- analysis ------------------------------------------------------------------------------------


def curve(rows, method, scene):
    rs = sorted(
        [r for r in rows if r["method"] == method and r["scene"] == scene], key=lambda r: r["n"]
    )
    return rs


def fit_order(n, err, dim):
    """Slope of log(err) vs log(h), h ~ N^(-1/dim)."""
    n, err = np.asarray(n, float), np.asarray(err, float)
    ok = np.isfinite(err) & (err > 0)
    if ok.sum() < 2:
        return float("nan")
    h = n[ok] ** (-1.0 / dim)
    return float(np.polyfit(np.log(h), np.log(err[ok]), 1)[0])


def time_to_error(times, errs, target):
    """First crossing of ``target`` along the curve (sorted by size), log-log interpolation."""
    t, e = np.asarray(times, float), np.asarray(errs, float)
    for i in range(len(e)):
        if e[i] <= target:
            if i == 0:
                return float(t[0]) if e[0] == target else float("nan")  # below at the first point
            le0, le1 = math.log(e[i - 1]), math.log(e[i])
            lt0, lt1 = math.log(t[i - 1]), math.log(t[i])
            s = (math.log(target) - le0) / (le1 - le0)
            return math.exp(lt0 + s * (lt1 - lt0))
    return float("nan")  # never reached


def _sif_ratios(mf_c, p2g, method):
    print(f"\n== {method}: time to reach a SIF error (log-log interpolation along each curve)")
    ratios = {}
    for target in (1e-3, 1e-4):
        tw = time_to_error([r["t_warm"] for r in mf_c], [r["sif_error"] for r in mf_c], target)
        tc = time_to_error([r["t_cold"] for r in mf_c], [r["sif_error"] for r in mf_c], target)
        tf = time_to_error([r["t_cold"] for r in p2g], [r["sif_error"] for r in p2g], target)
        d_m = time_to_error([r["n_dofs"] for r in mf_c], [r["sif_error"] for r in mf_c], target)
        d_f = time_to_error([r["n_dofs"] for r in p2g], [r["sif_error"] for r in p2g], target)
        if not math.isfinite(tf) and p2g and p2g[0]["sif_error"] < target:
            tf_note = f"< {p2g[0]['t_cold']:.3g} (already at the smallest mesh)"
        else:
            tf_note = f"{tf:.3g}"
        ratios[target] = (tw, tc, tf, d_m, d_f, tf_note)
        print(
            f"  SIF {target:.0e}: {method} warm {tw:.3g}s, cold {tc:.3g}s, dofs {d_m:.3g} | "
            f"FEM P2 graded {tf_note}s, dofs {d_f:.3g} | warm/P2 = {tw / tf:.3g}, "
            f"cold/P2 = {tc / tf:.3g}"
        )

    return ratios


def analyse(rows):
    print("\n== Convergence orders (slope of log error vs log h; h ~ N^(-1/2) 2D, N^(-1/3) 3D)")
    orders = {}
    for method in _mfpm_methods(rows) + [m for m, _, _ in FEM_METHODS]:
        c = curve(rows, method, "kirsch")
        if len(c) < 2:
            continue
        nn = [r["n_dofs"] / 2 for r in c]  # particles / nodes
        o = {q: fit_order(nn, [r[q] for r in c], 2) for q in ("sif_error", "displacement_l2")}
        o_tail = {
            q: fit_order(nn[-4:], [r[q] for r in c[-4:]], 2)
            for q in ("sif_error", "displacement_l2")
        }
        orders[("kirsch", method)] = (o, o_tail)
        print(
            f"  kirsch {method:15s} sif {o['sif_error']:5.2f} (last 4: {o_tail['sif_error']:5.2f})"
            f"  u_l2 {o['displacement_l2']:5.2f} (last 4: {o_tail['displacement_l2']:5.2f})"
        )
    c = curve(rows, "mfpm", "lame_sphere")
    if len(c) >= 2:
        nn = [r["n"] for r in c]
        o = {q: fit_order(nn, [r[q] for r in c], 3) for q in ("displacement_l2", "stress_l2")}
        # points with error > 1 are diverged solutions, not the asymptotic regime
        cc = [r for r in c if r["displacement_l2"] < 1.0]
        o_t = {
            q: fit_order([r["n"] for r in cc], [r[q] for r in cc], 3)
            for q in ("displacement_l2", "stress_l2")
        }
        orders[("lame_sphere", "mfpm")] = (o, o_t)
        print(
            f"  lame   mfpm            u_l2 {o['displacement_l2']:5.2f} (error<1 only: "
            f"{o_t['displacement_l2']:5.2f})  stress_l2 {o['stress_l2']:5.2f} (error<1 only: "
            f"{o_t['stress_l2']:5.2f})"
        )

    print("\n== Time to reach a hole-edge stress error (warm; FEM: its total)")
    for method in _mfpm_methods(rows) + [m for m, _, _ in FEM_METHODS]:
        c = curve(rows, method, "kirsch")
        if c and all(math.isfinite(r["hole_stress_max"]) for r in c):
            e = [r["hole_stress_max"] for r in c]
            for target in (1e-3, 3e-4):
                tw = time_to_error([r["t_warm"] for r in c], e, target)
                d = time_to_error([r["n_dofs"] for r in c], e, target)
                print(f"  {method:9s} hole_stress_max {target:.0e}: warm {tw:.3g}s, dofs {d:.3g}")

    p2g = curve(rows, "fem_p2_graded", "kirsch")
    ratios = {}
    for method in _mfpm_methods(rows):
        if curve(rows, method, "kirsch"):
            ratios[method] = _sif_ratios(curve(rows, method, "kirsch"), p2g, method)
    for method in _mfpm_methods(rows):
        mf_c = curve(rows, method, "kirsch")
        if not mf_c:
            continue
        r = mf_c[-1]
        print(f"\n== {method} stage breakdown at the largest Kirsch N = {int(r['n'])} (warm run)")
        for k in ("t_neighbours", "t_volumes", "t_assemble", "t_operators_warm", "t_solve"):
            print(f"  {k[2:]:15s} {r[k]:8.3f}s  ({100 * r[k] / r['t_warm']:5.1f}%)")
        print(
            f"  warm total      {r['t_warm']:8.3f}s;  cold total {r['t_cold']:.3f}s "
            f"(operators cold {r['t_operators_cold']:.3f}s, compile {r['t_compile']:.3f}s)"
        )
    return orders, ratios


# -- plots ---------------------------------------------------------------------------------------


def plot_kirsch(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(11, 9))
    styles = {
        "fem_p2_graded": ("C0", "s", "FEM P2 graded"),
        "fem_p2_uniform": ("C1", "^", "FEM P2 uniform"),
        "fem_p1_graded": ("C2", "v", "FEM P1 graded"),
    }
    mf_styles = {
        "mfpm": ("k", "MFPM order 2 (k=21)"),
        "mfpm_o3": ("C3", "MFPM order 3"),
        "mfpm_o4": ("C4", "MFPM order 4"),
    }
    for i, m in enumerate(_mfpm_methods(rows)[len(MFPM_METHODS) :]):
        mf_styles[m] = (f"C{5 + i}", f"MFPM {m[5:]}")
    for row_i, q in enumerate(("sif_error", "displacement_l2")):
        a0, a1 = ax[row_i]
        for m, (col, lab) in mf_styles.items():
            mf_c = curve(rows, m, "kirsch")
            if not mf_c:
                continue
            d = [r["n_dofs"] for r in mf_c]
            e = [r[q] for r in mf_c]
            a0.loglog(d, e, "-o", color=col, label=lab)
            a1.loglog([r["t_warm"] for r in mf_c], e, "-o", color=col, label=f"{lab} warm")
            if q == "sif_error" and all(math.isfinite(r["hole_stress_max"]) for r in mf_c):
                a0.loglog(
                    d,
                    [r["hole_stress_max"] for r in mf_c],
                    ":x",
                    color=col,
                    label=f"{lab}: hole_stress_max",
                )
        for m, (col, mk, lab) in styles.items():
            c = curve(rows, m, "kirsch")
            if not c:
                continue
            e = [r[q] for r in c]
            a0.loglog([r["n_dofs"] for r in c], e, "-", color=col, marker=mk, label=lab)
            a1.loglog([r["t_cold"] for r in c], e, "-", color=col, marker=mk, label=lab)
        for a in (a0, a1):
            a.grid(True, which="both", alpha=0.3)
            a.set_ylabel(q)
            if q == "sif_error":
                for tgt in (1e-3, 1e-4):
                    a.axhline(tgt, color="grey", lw=0.7, ls=":")
        a0.set_xlabel("number of unknowns (MFPM: 2N)")
        a1.set_xlabel("wall time [s] (2 shared cores, float64)")
        a0.legend(fontsize=8)
        a1.legend(fontsize=8)
    ax[0][0].set_title("Kirsch plate: SIF error vs unknowns")
    ax[0][1].set_title("Kirsch plate: SIF error vs wall time")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_lame(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = curve(rows, "mfpm", "lame_sphere")
    if not c:
        return
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.5))
    n = [r["n"] for r in c]
    for q, mk in (("displacement_l2", "o"), ("stress_l2", "s")):
        e = [r[q] for r in c]
        ax[0].loglog(n, e, "-", marker=mk, label=q)
        ax[1].loglog([r["t_warm"] for r in c], e, "-", marker=mk, label=f"{q} (warm)")
        ax[1].loglog([r["t_cold"] for r in c], e, "--", marker=mk, mfc="none", label=f"{q} (cold)")
    ax[0].set_xlabel("N particles")
    ax[1].set_xlabel("wall time [s] (2 shared cores, float64)")
    for a in ax:
        a.set_ylabel("relative L2 error")
        a.grid(True, which="both", alpha=0.3)
        a.legend(fontsize=8)
    ax[0].set_title("Lame sphere (cube-sphere, k=60, kernel): error vs N")
    ax[1].set_title("Lame sphere: error vs wall time")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smoke run (< 1 min), no csv overwrite")
    ap.add_argument("--plot-only", action="store_true", help="re-plot/analyse statics.csv")
    ap.add_argument("--parts", default="kirsch,fem,lame", help="comma list of kirsch,fem,lame")
    ap.add_argument(
        "--budget-s",
        type=float,
        default=1e9,
        help="wall budget for the whole sweep (sizes not started after it are skipped)",
    )
    ap.add_argument("--kirsch-n", default=None, help="comma list overriding the Kirsch MFPM sizes")
    ap.add_argument("--lame-n", default=None, help="comma list overriding the Lame sizes")
    ap.add_argument("--kirsch-orders", default="2,3,4", help="Taylor orders of the Kirsch sweep")
    ap.add_argument("--lame-orders", default="2", help="Taylor orders of the Lame sweep")
    ap.add_argument(
        "--kirsch-radial",
        default="1",
        help="comma list of Kirsch radial spacing exponents (rows other than 1 are named "
        "mfpm_o<p>_g<value>)",
    )
    ap.add_argument(
        "--single-run",
        action="store_true",
        help="one run per MFPM size, warm = its second solve (Lame 1e5: two runs "
        "needed more than 22 GB)",
    )
    ap.add_argument(
        "--repeats",
        type=int,
        default=1,
        help="warm runs per MFPM size and solves per FEM size; each row keeps the median "
        "(its stages those of the median run), against the machine's noise",
    )
    args = ap.parse_args(argv)
    global KIRSCH_N, LAME_N, SINGLE_RUN, REPEATS
    SINGLE_RUN = args.single_run
    if args.repeats < 1:
        ap.error(f"--repeats = {args.repeats}; use 1 or more")
    REPEATS = args.repeats
    if args.kirsch_n:
        KIRSCH_N = [int(float(v)) for v in args.kirsch_n.split(",")]
    if args.lame_n:
        LAME_N = [int(float(v)) for v in args.lame_n.split(",")]
    global CSV_PATH
    deadline = time.time() + args.budget_s
    rows = [] if args.quick else load_rows()
    if args.quick:
        import tempfile

        CSV_PATH = os.path.join(tempfile.gettempdir(), "statics_quick.csv")
    if not args.plot_only:
        parts = args.parts.split(",")
        if "fem" in parts:
            sweep_fem(rows, FEM_DOFS_QUICK if args.quick else FEM_DOFS, deadline)
        if "kirsch" in parts:
            for order in [int(v) for v in args.kirsch_orders.split(",")]:
                sizes = KIRSCH_N_QUICK if args.quick else KIRSCH_N
                for g in [float(v) for v in args.kirsch_radial.split(",")]:
                    sweep_kirsch(rows, sizes, deadline, order, g)
        if "lame" in parts:
            for order in [int(v) for v in args.lame_orders.split(",")]:
                sweep_lame(rows, LAME_N_QUICK if args.quick else LAME_N, deadline, order)
    analyse(rows)
    if not args.quick:
        plot_kirsch(rows, os.path.join(RESULTS, "kirsch_work_precision.png"))
        plot_lame(rows, os.path.join(RESULTS, "lame_work_precision.png"))
        print(f"\nwrote {CSV_PATH} and the two plots in {RESULTS}")


if __name__ == "__main__":
    main()
