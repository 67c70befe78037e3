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

Usage: ``python benchmarks/default_stability.py [--parts spectra,large,accuracy] [--quick]``.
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


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--parts", default="spectra,large,accuracy")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", default="", help="comma-separated cloud names (spectra part)")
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


if __name__ == "__main__":
    main()
