"""Stable defaults: growth of simulate's default damped scheme on user-built clouds.

The question is which library defaults (``discretize``'s ``weights`` and ``k`` per dimension,
the damping strength of ``_stabilize.py``) give no growing mode on a cloud a user builds
without the scenes' tuned options. Every spectrum is taken with simulate's own default
stabilisation, read from its signature and passed explicitly to ``mf.stability.spectrum``.

1. ``spectra`` (``results/default_stability.csv``): user clouds (unit square and unit cube
   grids with Dirichlet / traction / symmetry mixes and their corners, structured and jittered
   interiors up to 0.2 h; the annulus and bar scenes' problems, which a user reaches through
   ``scene.problem``) x candidate (weights, k) x several sizes; dense eigenvalues of
   ``K~ / rho``. Per row: the plain growth rate, the growth of simulate's default scheme,
   the smallest Caughey strength (p = 1, 2, 3) that removes every growing mode, Rayleigh and
   (on the small clouds) hyperviscosity growth, positive real eigenvalues (which no damping
   removes), and the plain and damped critical steps.
2. ``large`` (same CSV): the issue's square at 65 x 65 (and 3D at 14^3), ARPACK extremes
   (``spectrum``'s path above ``dense_max``), so the growth there is a lower bound.
3. ``accuracy`` (``results/default_stability_accuracy.csv``): static manufactured-solution
   error on the issue's square (Dirichlet on two sides, exact tractions on two) and the cube
   analogue, at three sizes each, per candidate, with the fitted order.
4. ``cost`` (``results/default_stability_cost.csv``): what simulate's pre-run growth estimate
   (``_spectral.growth_estimate``, 80 Arnoldi steps) costs against the run it guards: the bar
   and the annulus scenes (their own discretisation, ``scene.discretize()``, and t_end) and
   the issue's square (exact displacement on two sides, exact tractions on two, body force,
   t_end = 1), at N ~ 1e3 and 1e4. Per row: the first default run (``check_stability="off"``:
   critical step, compile and stepping), the median of 3 warm repeats of it, the median of 3
   estimates on a cold estimate cache (the matvec kernel is compiled by the run's critical
   step, as in simulate), the cached estimate, the growth found, and a growing control (the
   same cloud with voronoi weights, plain scheme) with its growth and estimate time.

5. ``convergence`` (``results/default_stability_convergence.csv``): the estimate's growth
   rate after m = 20 ... 160 Arnoldi steps (Ritz values of ``K~ / rho`` mapped through the
   damped first-order equation, as ``_spectral.growth_estimate`` does) against the dense
   eigenvalues (N ~ 1e3; ``--n 10000`` gives the m-sequence alone), on growing clouds
   (voronoi weights: plain and damped) and the library defaults.

Usage: ``python benchmarks/default_stability.py [--parts spectra,large,accuracy,cost,convergence]
[--quick] [--n N]``.
"""

from __future__ import annotations

import argparse
import csv
import inspect
import math
import pathlib
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import mfpm_jax as mf  # noqa: E402
from mfpm_jax._condense import blocks  # noqa: E402

RESULTS = pathlib.Path(__file__).parent / "results"
DEFAULT_STAB = inspect.signature(mf.simulate).parameters["stabilization"].default
MATERIAL = dict(E=1.0, nu=0.3, rho=1.0, plane="strain")
ALPHAS = (0.003, 0.01, 0.03, 0.06, 0.1, 0.3, 1.0, 3.0)

# candidate (weights, k) per dimension; the first is the library default this study started from
CANDIDATES = {
    2: [("voronoi", 13), ("kernel", 13), ("unit", 13), ("kernel", 9)],
    3: [("voronoi", 27), ("kernel", 27), ("kernel", 19)],
}


# -- user-style clouds --------------------------------------------------------------------------


def box_cloud(n, dim, jitter=0.0, seed=0):
    """Unit box grid of n points a side; one boundary set per face (1: x=0, 2: x=1, 3: y=0,
    ...), corner and edge particles in every set they touch; interior points moved by up to
    ``jitter * h`` per coordinate."""
    ax = np.linspace(0.0, 1.0, n)
    g = np.stack(np.meshgrid(*([ax] * dim), indexing="ij"), -1).reshape(-1, dim)
    h = 1.0 / (n - 1)
    on = [(np.isclose(g[:, a], 0.0), np.isclose(g[:, a], 1.0)) for a in range(dim)]
    interior = ~np.any([m for pair in on for m in pair], axis=0)
    p = g.copy()
    rng = np.random.default_rng(seed)
    p[interior] += jitter * h * rng.uniform(-1.0, 1.0, (int(interior.sum()), dim))
    tags = np.zeros((len(p), 2 * dim), int)
    normals = np.zeros((len(p), 2 * dim, dim))
    for a in range(dim):
        for s in (0, 1):
            j = 2 * a + s
            tags[on[a][s], j] = j + 1
            normals[on[a][s], j, a] = 1.0 if s else -1.0
    order = np.argsort(tags == 0, axis=1, kind="stable")  # sets first, zero padding last
    tags = np.take_along_axis(tags, order, 1)
    normals = np.take_along_axis(normals, order[..., None], 1)
    m = int((tags > 0).sum(1).max())
    return mf.Cloud(p, tags=tags[:, :m], normals=normals[:, :m])


def exact_field(dim):
    """A smooth displacement that no quadratic fit reproduces, its stress and body force."""
    lam = MATERIAL["E"] * MATERIAL["nu"] / ((1 + MATERIAL["nu"]) * (1 - 2 * MATERIAL["nu"]))
    mu = MATERIAL["E"] / (2 * (1 + MATERIAL["nu"]))

    def u1(x):
        if dim == 2:
            return 0.1 * jnp.array([jnp.sin(1.3 * x[0] + 0.4 * x[1]), jnp.cos(0.7 * x[0] - x[1])])
        return 0.1 * jnp.array(
            [
                jnp.sin(1.3 * x[0] + 0.4 * x[1] - 0.2 * x[2]),
                jnp.cos(0.7 * x[0] - x[1] + 0.5 * x[2]),
                jnp.sin(0.3 * x[0] + 0.8 * x[1] + 1.1 * x[2]),
            ]
        )

    def sig1(x):
        g = jax.jacfwd(u1)(x)
        e = 0.5 * (g + g.T)
        return lam * jnp.trace(e) * jnp.eye(dim) + 2 * mu * e

    def b1(x):
        d = jax.jacfwd(sig1)(x)  # d[i, j, k] = d sigma_ij / d x_k
        return -jnp.einsum("ijj->i", d)

    u = jax.vmap(u1)
    sig = jax.vmap(sig1)
    return u, sig, (lambda x, t: jax.vmap(b1)(x))


def box_problem(n, dim, mix, jitter=0.0, seed=0, exact=False):
    """``mix``: one letter per face (x=0, x=1, y=0, y=1, ...): D(isplacement), T(raction),
    S(ymmetry). With ``exact``, the values are those of :func:`exact_field` (S faces are not
    allowed then), otherwise zero."""
    cloud = box_cloud(n, dim, jitter, seed)
    u, sig, b = exact_field(dim)
    bcs = {}
    for j, c in enumerate(mix):
        a, s = divmod(j, 2)
        nrm = np.zeros(dim)
        nrm[a] = 1.0 if s else -1.0
        if c == "S":
            bcs[j + 1] = mf.Symmetry()
        elif c == "D":
            bcs[j + 1] = mf.Displacement((lambda x, t: u(x)) if exact else np.zeros(dim))
        else:
            bcs[j + 1] = mf.Traction(
                (lambda x, t, nrm=jnp.asarray(nrm): sig(x) @ nrm) if exact else np.zeros(dim)
            )
    return mf.Problem(cloud, mf.Material(**MATERIAL), bcs, body_force=b if exact else None)


def cloud_cases(quick=False):
    """``(name, dim, n, jitter, problem_factory, candidates)``: n is points a side (boxes) or
    the scene's n; candidates are the (weights, k) pairs measured on that cloud."""
    cases = []
    two, all2 = CANDIDATES[2][:2], CANDIDATES[2]
    three = CANDIDATES[3][:2]

    def add(name, dim, n, jitters, make, cand):
        for j in jitters:
            cases.append((name, dim, n, j, lambda n=n, j=j: make(n, j), cand))

    # DTDT is the square: x = 0 and y = 0 fixed, tractions on x = 1 and y = 1
    sq = lambda n, j: box_problem(n, 2, "DTDT", j)  # noqa: E731
    add("square_DTDT", 2, 17, (0.0, 0.2), sq, all2)
    if not quick:
        add("square_DTDT", 2, 17, (0.1,), sq, two)
        add("square_DTDT", 2, 25, (0.2,), sq, two)
        add("square_DTDT", 2, 33, (0.0,), sq, two)
        # one clamped side; symmetry quarter; symmetry + clamp + traction
        for mix, j in (("DTTT", 0.2), ("STST", 0.2), ("SDTT", 0.1)):
            add(f"square_{mix}", 2, 17, (j,), lambda n, j, m=mix: box_problem(n, 2, m, j), two)
    add("cube_DTDTDT", 3, 7, (0.0, 0.2), lambda n, j: box_problem(n, 3, "DTDTDT", j), CANDIDATES[3])
    if not quick:
        add("cube_STSTST", 3, 7, (0.2,), lambda n, j: box_problem(n, 3, "STSTST", j), three)
        for name, scene, n, dim in (
            ("annulus", mf.scenes.annulus, 270, 2),
            ("bar", mf.scenes.impulse_bar, 156, 2),
            ("bar3d", mf.scenes.impulse_bar_3d, 300, 3),
        ):
            add(
                f"scene_{name}",
                dim,
                n,
                (0.2,),
                lambda n, j, scene=scene: scene(n=n, jitter=j).problem,
                two if dim == 2 else three,
            )
    return cases


# -- measurement --------------------------------------------------------------------------------


def growth(disc, stab):
    return mf.stability.spectrum(disc, stabilization=stab)


def threshold(disc, p):
    """Smallest Caughey alpha of ALPHAS (power p) with growth <= 1e-6; inf if none."""
    for a in ALPHAS:
        if growth(disc, mf.Stabilization("caughey", alpha=a, p=p)).growth_rate <= 1e-6:
            return a
    return math.inf


def spectra_row(name, dim, n, jitter, make, weights, k, hyper, dense_max=4000):
    t0 = time.perf_counter()
    prob = make()
    try:
        disc = mf.discretize(prob, k=k, weights=weights)
    except ValueError as err:  # singular stencils
        return dict(
            cloud=name,
            dim=dim,
            n=n,
            N=len(prob.cloud.points),
            jitter=jitter,
            weights=weights,
            k=k,
            note=f"discretize: {str(err)[:60]}",
        )
    plain = mf.stability.spectrum(disc, stabilization=None, dense_max=dense_max)
    dflt = mf.stability.spectrum(disc, stabilization=DEFAULT_STAB, dense_max=dense_max)
    lam = plain.eigenvalues
    tol = 1e-8 * np.abs(lam).max()
    posreal = int(np.sum((lam.real > tol) & (np.abs(lam.imag) <= tol)))
    row = dict(
        cloud=name,
        dim=dim,
        n=n,
        N=len(prob.cloud.points),
        jitter=jitter,
        weights=weights,
        k=k,
        dense=plain.dense,
        plain_growth=plain.growth_rate,
        default_growth=dflt.growth_rate,
        default_decay=dflt.decay_rate,
        pos_real=posreal,
        plain_dt=plain.critical_dt,
        default_dt=dflt.critical_dt,
        rayleigh_growth=growth(disc, "rayleigh").growth_rate,
    )
    for p in (1, 2, 3):
        row[f"alpha_p{p}"] = threshold(disc, p)
    if hyper:
        row["hyper_growth"] = growth(disc, "hyperviscosity").growth_rate
    row["seconds"] = round(time.perf_counter() - t0, 1)
    return row


FIELDS = [
    "cloud",
    "dim",
    "n",
    "N",
    "jitter",
    "weights",
    "k",
    "dense",
    "plain_growth",
    "default_growth",
    "default_decay",
    "pos_real",
    "plain_dt",
    "default_dt",
    "rayleigh_growth",
    "alpha_p1",
    "alpha_p2",
    "alpha_p3",
    "hyper_growth",
    "seconds",
    "note",
]


def run_spectra(quick, out, only=None):
    with open(out, "a", newline="") as f:
        w = csv.DictWriter(f, FIELDS)
        if f.tell() == 0:
            w.writeheader()
        for name, dim, n, jitter, make, cand in cloud_cases(quick):
            if only and name not in only:
                continue
            for weights, k in cand:
                # hyperviscosity needs a dense 2 nI eigensolve: the smallest boxes only
                hyper = name in ("square_DTDT", "cube_DTDTDT") and n in (17, 7)
                row = spectra_row(name, dim, n, jitter, make, weights, k, hyper=hyper)
                w.writerow(row)
                f.flush()
                print(
                    {
                        a: row.get(a)
                        for a in (
                            "cloud",
                            "n",
                            "jitter",
                            "weights",
                            "k",
                            "plain_growth",
                            "default_growth",
                            "pos_real",
                            "alpha_p2",
                            "seconds",
                        )
                    },
                    flush=True,
                )


def run_large(out, configs):
    """ARPACK extremes above dense_max: the issue's square at 65 x 65, the cube at 14^3."""
    with open(out, "a", newline="") as f:
        w = csv.DictWriter(f, FIELDS)
        if f.tell() == 0:
            w.writeheader()
        for name, dim, n, mix in (("square_DTDT", 2, 65, "DTDT"), ("cube_DTDTDT", 3, 14, "DTDTDT")):
            for jitter in (0.0, 0.2):
                for weights, k in configs[dim]:
                    t0 = time.perf_counter()
                    prob = box_problem(n, dim, mix, jitter)
                    disc = mf.discretize(prob, k=k, weights=weights)
                    plain = mf.stability.spectrum(disc, stabilization=None)
                    dflt = mf.stability.spectrum(disc, stabilization=DEFAULT_STAB)
                    row = dict(
                        cloud=name,
                        dim=dim,
                        n=n,
                        N=len(prob.cloud.points),
                        jitter=jitter,
                        weights=weights,
                        k=k,
                        dense=plain.dense,
                        plain_growth=plain.growth_rate,
                        default_growth=dflt.growth_rate,
                        default_decay=dflt.decay_rate,
                        plain_dt=plain.critical_dt,
                        default_dt=dflt.critical_dt,
                        seconds=round(time.perf_counter() - t0, 1),
                        note="ARPACK extremes: growth is a lower bound",
                    )
                    w.writerow(row)
                    f.flush()
                    print(row, flush=True)


def run_accuracy(out, quick):
    fields = [
        "cloud",
        "dim",
        "weights",
        "k",
        "n",
        "N",
        "h",
        "err_max",
        "err_l2",
        "order_max",
        "order_l2",
    ]
    sizes = {2: (17, 33) if quick else (17, 33, 65), 3: (6, 8) if quick else (6, 8, 11)}
    mixes = {2: "DTDT", 3: "DTDTDT"}
    with open(out, "w", newline="") as f:
        w = csv.DictWriter(f, fields)
        w.writeheader()
        for dim in (2, 3):
            for weights, k in CANDIDATES[dim][:2]:
                hs, emax, el2, rows = [], [], [], []
                for n in sizes[dim]:
                    prob = box_problem(n, dim, mixes[dim], exact=True)
                    u, _, _ = exact_field(dim)
                    ue = np.asarray(u(jnp.asarray(prob.cloud.points)))
                    uh = np.asarray(
                        mf.solve_static(mf.discretize(prob, k=k, weights=weights)).displacement
                    )
                    e = np.linalg.norm(uh - ue, axis=1)
                    hs.append(1.0 / (n - 1))
                    emax.append(e.max() / np.abs(ue).max())
                    el2.append(np.sqrt(np.mean(e**2)) / np.sqrt(np.mean(ue**2)))
                    rows.append(
                        dict(
                            cloud=f"box_{mixes[dim]}",
                            dim=dim,
                            weights=weights,
                            k=k,
                            n=n,
                            N=len(ue),
                            h=hs[-1],
                            err_max=emax[-1],
                            err_l2=el2[-1],
                        )
                    )
                om = np.polyfit(np.log(hs), np.log(emax), 1)[0]
                ol = np.polyfit(np.log(hs), np.log(el2), 1)[0]
                for r in rows:
                    r.update(order_max=round(om, 2), order_l2=round(ol, 2))
                    w.writerow(r)
                f.flush()
                print(
                    weights,
                    k,
                    dim,
                    [f"{e:.3g}" for e in emax],
                    "order",
                    round(om, 2),
                    [f"{e:.3g}" for e in el2],
                    round(ol, 2),
                    flush=True,
                )


def _timed(fn):
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w0, time.process_time() - c0


def _estimate_times(disc, stab, repeats=3):
    """Median wall / CPU seconds of the growth estimate on a cold estimate cache, its growth
    and matvecs, and the seconds of a cached call."""
    from mfpm_jax import _spectral
    from mfpm_jax._stabilize import resolve_stabilization

    mat = disc.problem.material
    res = resolve_stabilization(disc, mat, stab)
    mf.critical_dt(disc, stabilization=stab)  # simulate's plan computes it first
    walls, cpus = [], []
    for _ in range(repeats):
        disc._cache.get("spectrum", {}).clear()
        disc._cache.get("growth_ritz", {}).clear()  # the Ritz values, cached per nu
        est, w, c = _timed(lambda: _spectral.growth_estimate(disc, mat, res))
        walls.append(w)
        cpus.append(c)
    _, cached, _ = _timed(lambda: _spectral.growth_estimate(disc, mat, res))
    return float(np.median(walls)), float(np.median(cpus)), est, cached


def run_cost(out, quick):
    sizes = (1000,) if quick else (1000, 10000)
    rows = []
    for n in sizes:
        side = int(round(math.sqrt(n)))
        cases = [
            ("bar", lambda n=n: mf.scenes.impulse_bar(n=n), None),
            ("annulus", lambda n=n: mf.scenes.annulus(n=n), None),
            ("square_DTDT", None, lambda side=side: box_problem(side, 2, "DTDT", exact=True)),
        ]
        for name, scene, problem in cases:
            if scene is not None:
                sc = scene()
                disc, t_end, prob = sc.discretize(), float(sc.defaults["t_end"]), sc.problem
            else:
                prob = problem()
                disc, t_end = mf.discretize(prob), 1.0
            kw = dict(save_every=10, throw=False, check_stability="off")
            tr, first, first_cpu = _timed(lambda: mf.simulate(disc, t_end, **kw))
            warm = [_timed(lambda: mf.simulate(disc, t_end, **kw))[1:] for _ in range(3)]
            warm_wall = float(np.median([w for w, _ in warm]))
            est_wall, est_cpu, est, cached = _estimate_times(disc, DEFAULT_STAB)
            control = mf.discretize(prob, weights="voronoi")  # a growing control
            c_wall, _, c_est, _ = _estimate_times(control, None, repeats=1)
            row = dict(
                case=name,
                n=disc.n,
                n_interior_dofs=len(blocks(disc.structure).I),
                t_end=t_end,
                n_steps=tr.n_steps,
                run_first_s=round(first, 3),
                run_first_cpu_s=round(first_cpu, 3),
                run_warm_s=round(warm_wall, 3),
                estimate_s=round(est_wall, 4),
                estimate_cpu_s=round(est_cpu, 4),
                estimate_over_first=round(est_wall / first, 4),
                estimate_over_warm=round(est_wall / warm_wall, 4),
                cached_estimate_s=f"{cached:.1e}",
                matvecs=est.n_matvecs,
                growth_default=f"{est.growth_rate:.3g}",
                growth_control_voronoi_plain=f"{c_est.growth_rate:.3g}",
                control_estimate_s=round(c_wall, 4),
            )
            print(row, flush=True)
            rows.append(row)
    with open(out, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def run_convergence(out, n):
    from mfpm_jax import _spectral
    from mfpm_jax._stabilize import resolve_stabilization

    side = int(round(math.sqrt(n)))
    bar = lambda: mf.scenes.impulse_bar(n=n, jitter=0.2).problem  # noqa: E731
    square = lambda: box_problem(side, 2, "DTDT")  # noqa: E731
    cases = [
        ("bar_jitter0.2", bar, dict(k=13, weights="voronoi"), None),
        ("bar_jitter0.2", bar, dict(k=13, weights="voronoi"), "caughey"),
        ("bar_jitter0.2", bar, {}, "caughey"),
        ("square_DTDT", square, dict(k=13, weights="voronoi"), "caughey"),
        ("square_DTDT", square, {}, "caughey"),
        ("square_DTDT", square, {}, None),
        ("annulus_jitter0.2", lambda: mf.scenes.annulus(n=n, jitter=0.2).problem, {}, "caughey"),
    ]
    steps = (20, 40, 60, 80, 120, 160)
    rows = []
    for name, make, opts, stab in cases:
        disc = mf.discretize(make(), **opts)
        mat = disc.problem.material
        res = resolve_stabilization(disc, mat, stab)
        nI = len(blocks(disc.structure).I)
        op = _spectral._host(_spectral.condensed_matvec(disc, mat))
        row = dict(
            cloud=name,
            n=disc.n,
            weights=opts.get("weights", "default"),
            stabilization=res.kind,
        )
        if nI <= 4000:
            lam = np.linalg.eigvals(_spectral.dense_condensed(disc))
            row["dense"] = f"{max(_spectral._first_order_growth(res, lam), 0.0):.4g}"
        for m in steps:
            ritz, _ = _spectral._ritz_values(op, nI, m)
            row[f"m{m}"] = f"{max(_spectral._first_order_growth(res, ritz), 0.0):.4g}"
        print(row, flush=True)
        rows.append(row)
    names = list(dict.fromkeys(k for r in rows for k in r))
    with open(out, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=names)
        w.writeheader()
        w.writerows(rows)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--parts", default="spectra,large,accuracy")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", default="", help="comma-separated cloud names (spectra part)")
    ap.add_argument("--n", type=int, default=1000, help="particles (convergence part)")
    args = ap.parse_args()
    RESULTS.mkdir(exist_ok=True)
    parts = args.parts.split(",")
    print("simulate's default stabilization:", DEFAULT_STAB, flush=True)
    if "spectra" in parts:
        run_spectra(args.quick, RESULTS / "default_stability.csv", set(args.only.split(",")) - {""})
    if "large" in parts:
        run_large(
            RESULTS / "default_stability.csv",
            {2: [("voronoi", 13), ("kernel", 13)], 3: [("voronoi", 27), ("kernel", 27)]},
        )
    if "accuracy" in parts:
        run_accuracy(RESULTS / "default_stability_accuracy.csv", args.quick)
    if "cost" in parts:
        run_cost(RESULTS / "default_stability_cost.csv", args.quick)
    if "convergence" in parts:
        name = "default_stability_convergence" + ("" if args.n == 1000 else f"_{args.n}")
        run_convergence(RESULTS / f"{name}.csv", args.n)


if __name__ == "__main__":
    main()
