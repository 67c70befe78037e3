"""Stability stress test: growing modes of the condensed operator, plain vs stabilised.

1. Spectra (``results/stability.csv``): dynamic scenes x layouts (structured, jitter 0.1 / 0.2 /
   0.3, random interior) x k x weights, dense eigenvalues of ``K~ / rho``; growth rate and
   critical dt without damping, with Rayleigh damping and with Caughey damping (the default;
   both exact per mode, from the same eigenvalues) and, on a subset, with hyperviscosity
   (dense first-order eigensolve).
2. Plot (``results/stability_spectra.png``): the first-order eigenvalues mu in the complex
   plane, plain vs stabilised, on two cases.
3. Accuracy and cost (``results/stability_accuracy.csv``): annulus ``displacement_l2`` at four
   resolutions (fitted order), impulse-bar ``stress_l2`` / ``stress_max`` (fitted order), and
   warm time per step (ratio to the plain scheme on the same discretisation).
4. Long runs (``results/stability_longrun.csv``): the bar for >= 1e5 steps, windowed energy
   ``2 <W>`` (twice the mean strain energy over 4 periods, = total energy for a conservative
   linear system by the virial theorem), and the annulus for >= 1e5 steps, energy against the
   exact history; the time to blow-up when there is one.

5. Boundary mixes (``results/stability_mixes.csv``): bar and annulus with all-displacement,
   symmetry or all-traction variants of their boundaries, float64 and float32 operators.

Usage: ``python benchmarks/stability.py [--quick] [--parts spectra,mixes,accuracy,long]``
(quick: a subset, < 3 min).
"""

from __future__ import annotations

import argparse
import csv
import pathlib
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import mfpm_jax as mf  # noqa: E402

RESULTS = pathlib.Path(__file__).parent / "results"
SCENES = {
    "impulse_bar": mf.scenes.impulse_bar,
    "annulus": mf.scenes.annulus,
    "impulse_bar_3d": mf.scenes.impulse_bar_3d,
}


def random_interior(scene, seed=0):
    """The scene's problem with its interior particles replaced by uniform random points
    (same count, boundary particles kept, at least h/3 from the boundary)."""
    cl = scene.problem.cloud
    p = np.asarray(cl.points, float)
    tags = np.asarray(cl.tags).reshape(len(p), -1)
    inner = np.all(tags == 0, axis=1)
    rng = np.random.default_rng(seed)
    n_in = int(inner.sum())
    h = (np.prod(np.ptp(p, axis=0)) / len(p)) ** (1 / p.shape[1])
    new = []
    lo, hi = p.min(0), p.max(0)
    if scene.name == "annulus":
        while len(new) < n_in:
            q = rng.uniform(lo, hi, size=(4 * n_in, 2))
            r = np.linalg.norm(q, axis=1)
            ok = (r > 1 + h / 3) & (r < 2 - h / 3) & (q[:, 0] > h / 3) & (q[:, 1] > h / 3)
            new.extend(q[ok])
    else:
        q = rng.uniform(lo + h / 3, hi - h / 3, size=(n_in, p.shape[1]))
        new.extend(q)
    p2 = p.copy()
    p2[inner] = np.asarray(new[:n_in])
    cloud = mf.Cloud(p2, tags=cl.tags, normals=cl.normals)
    pr = scene.problem
    return mf.Problem(cloud, pr.material, pr.bcs, pr.body_force)


def problem_for(scene_name, n, layout, seed=0):
    if layout == "random":
        return random_interior(SCENES[scene_name](n=n), seed)
    jit = 0.0 if layout == "structured" else float(layout.split("_")[1])
    return SCENES[scene_name](n=n, jitter=jit, seed=seed).problem


def spectra(cases, rows, keep, path=None):
    for scene_name, n, layouts, combos, hyper in cases:
        for layout in layouts:
            prob = problem_for(scene_name, n, layout)
            for k, w in combos:
                if True:
                    start = len(rows)
                    t0 = time.perf_counter()
                    row = {
                        "scene": scene_name,
                        "n": len(prob.cloud.points),
                        "layout": layout,
                        "k": k,
                        "weights": w,
                    }
                    try:
                        disc = mf.discretize(prob, k=k, weights=w)
                    except ValueError as err:
                        print(f"  {scene_name} {layout} k={k} {w}: {str(err)[:70]}")
                        rows.append({**row, "stabilization": "none", "note": "singular stencil"})
                        continue
                    sp = mf.stability.spectrum(disc, stabilization=None)
                    lam = sp.eigenvalues
                    tol = 1e-8 * np.abs(lam).max()
                    n_pos = int(np.sum((lam.real > tol) & (np.abs(lam.imag) <= tol)))
                    base = {**row, "omega_max": sp.omega_max, "n_positive_real": n_pos}
                    rows.append(
                        {
                            **base,
                            "stabilization": "none",
                            "growth_rate": sp.growth_rate,
                            "critical_dt": sp.critical_dt,
                            "decay_rate": 0.0,
                        }
                    )
                    damped = {}
                    for kind in ("rayleigh", "caughey"):  # exact per mode, cached eigenvalues
                        damped[kind] = sd = mf.stability.spectrum(disc, stabilization=kind)
                        rows.append(
                            {
                                **base,
                                "stabilization": kind,
                                "growth_rate": sd.growth_rate,
                                "decay_rate": sd.decay_rate,
                                "critical_dt": sd.critical_dt,
                            }
                        )
                    if (k, w) in hyper and layout in ("structured", "jitter_0.2"):
                        sh = mf.stability.spectrum(disc, stabilization="hyperviscosity")
                        rows.append(
                            {
                                **base,
                                "stabilization": "hyperviscosity",
                                "growth_rate": sh.growth_rate,
                                "decay_rate": sh.decay_rate,
                                "critical_dt": sh.critical_dt,
                            }
                        )
                        if (scene_name, layout, k, w) in keep:
                            keep[(scene_name, layout, k, w)] = {
                                "none": np.concatenate([np.sqrt(lam + 0j), -np.sqrt(lam + 0j)]),
                                "rayleigh": damped["rayleigh"].first_order,
                                "caughey": damped["caughey"].first_order,
                                "hyperviscosity": sh.first_order,
                            }
                    g = [r["growth_rate"] for r in rows[start:]]
                    if path is not None:  # written as it goes: a cut-short run keeps its rows
                        write(path, rows)
                    print(
                        f"  {scene_name:14s} n={row['n']:5d} {layout:10s} k={k:2d} {w:8s} "
                        f"growth none/ray/caughey(/hyp) = {' / '.join(f'{x:.3g}' for x in g)} "
                        f"pos_real={n_pos} ({time.perf_counter() - t0:.1f} s)",
                        flush=True,
                    )


def plot_spectra(keep, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = [(key, v) for key, v in keep.items() if v is not None]
    fig, axes = plt.subplots(1, len(cases), figsize=(6 * len(cases), 4.5), squeeze=False)
    for ax, (key, v) in zip(axes[0], cases):
        for name, mk, col in (
            ("none", "o", "k"),
            ("rayleigh", "x", "C0"),
            ("caughey", "s", "C2"),
            ("hyperviscosity", "+", "C3"),
        ):
            mu = v[name]
            ax.scatter(mu.real, mu.imag, s=10, marker=mk, c=col, label=name, alpha=0.7)
        ax.axvline(0.0, color="gray", lw=0.8)
        ax.set_xscale("symlog", linthresh=1e-2)
        ax.set_xlabel("Re mu [1/time] (symlog)")
        ax.set_ylabel("Im mu")
        ax.set_title(f"{key[0]} {key[1]} k={key[2]} {key[3]}")
        ax.legend(loc="upper left", fontsize=8)
    fig.suptitle("first-order eigenvalues mu of [[0, I], [K~/rho, -C]]: plain vs stabilised")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def fitted_order(ns, errs):
    h = np.asarray(ns, float) ** -0.5
    return float(np.polyfit(np.log(h), np.log(errs), 1)[0])


def per_step_time(disc, stab, t_end, repeats=3, **kw):
    mf.simulate(disc, t_end, stabilization=stab, throw=False, save_every=10**9, **kw)  # compile
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        tr = mf.simulate(disc, t_end, stabilization=stab, throw=False, save_every=10**9, **kw)
        jax.block_until_ready(tr.displacement)
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)) / tr.n_steps, tr.n_steps


def accuracy(ann_cfg, bar_cfg, ann_ns, bar_ns, rows):
    """(k, weights, stabilization) configs; stabilization "none" is the plain scheme."""
    for k, w, stab in ann_cfg:
        ns, errs = [], []
        for n in ann_ns:
            rep = mf.scenes.annulus(n=n).run(k=k, weights=w, stabilization=stab)
            ns.append(rep["n_particles"])
            errs.append(rep["errors"]["displacement_l2"])
            rows.append(
                {
                    "scene": "annulus",
                    "n": rep["n_particles"],
                    "k": k,
                    "weights": w,
                    "stabilization": stab,
                    "stable": rep["stable"],
                    "n_steps": rep["n_steps"],
                    "dt": rep["dt"],
                    "displacement_l2": errs[-1],
                }
            )
        order = fitted_order(ns, errs)
        rows.append(
            {
                "scene": "annulus",
                "n": "order",
                "k": k,
                "weights": w,
                "stabilization": stab,
                "displacement_l2": order,
            }
        )
        print(
            f"  annulus k={k} {w} {stab}: errs {[f'{e:.2e}' for e in errs]} order {order:.2f}",
            flush=True,
        )
    for k, w, stab in bar_cfg:
        ns, errs = [], []
        for n in bar_ns:
            rep = mf.scenes.impulse_bar(n=n).run(k=k, weights=w, stabilization=stab)
            disc = rep["_disc"]
            sec, steps = per_step_time(disc, stab, 0.5)
            sec0, _ = per_step_time(disc, "none", 0.5)
            ns.append(rep["n_particles"])
            errs.append(rep["errors"]["stress_max"])
            rows.append(
                {
                    "scene": "impulse_bar",
                    "n": rep["n_particles"],
                    "k": k,
                    "weights": w,
                    "stabilization": stab,
                    "stable": rep["stable"],
                    "n_steps": rep["n_steps"],
                    "dt": rep["dt"],
                    "stress_l2": rep["errors"]["stress_l2"],
                    "stress_max": rep["errors"]["stress_max"],
                    "ms_per_step": 1e3 * sec,
                    "step_cost_ratio": sec / sec0,
                }
            )
            print(
                f"  bar n={rep['n_particles']} k={k} {w} {stab}: stable={rep['stable']} "
                f"stress_l2 {rep['errors']['stress_l2']:.3g} max {rep['errors']['stress_max']:.3g}"
                f" dt {rep['dt']:.4g} {1e3 * sec:.3f} ms/step ({sec / sec0:.2f}x plain)",
                flush=True,
            )
        if len(ns) > 1:
            order = fitted_order(ns, errs)
            rows.append(
                {
                    "scene": "impulse_bar",
                    "n": "order",
                    "k": k,
                    "weights": w,
                    "stabilization": stab,
                    "stress_max": order,
                }
            )
            print(f"  bar k={k} {w} {stab}: stress_max order {order:.2f}", flush=True)


def strain_energy_observer(disc):
    """``observe(t, u) -> W = 1/2 sum_i V_i sigma_i : eps_i`` (scalar)."""
    mat = disc.problem.material
    vol = jnp.asarray(
        mf.voronoi_volumes(np.asarray(disc.points), np.asarray(disc.normals))
        if disc.volumes is None
        else disc.volumes
    )
    D = disc.first_derivatives  # [N, K, dim]
    nbr = jnp.asarray(disc.neighbours)
    lam, mu = mat.lame(disc.dim)

    def observe(t, u):
        grad = jnp.einsum("nkd,nkc->ncd", D, u[nbr])  # [N, comp, dir]
        eps = 0.5 * (grad + jnp.swapaxes(grad, 1, 2))
        tr = jnp.trace(eps, axis1=1, axis2=2)
        w = lam * tr**2 + 2 * mu * jnp.sum(eps * eps, axis=(1, 2))
        return 0.5 * jnp.sum(vol * w)

    return observe


def long_run(configs, n, n_steps, rows):
    """The impulse bar for n_steps at 0.9 of each scheme's critical step: energy 2 <W> over
    windows of 4 periods after the pulse (t >= 1), and the time to blow-up if any."""
    period = 4.0  # 4 L / c
    for k, w, stab in configs:
        sc = mf.scenes.impulse_bar(n=n)
        disc = mf.discretize(sc.problem, k=k, weights=w)
        dt = 0.9 * mf.critical_dt(disc, stabilization=stab)
        t_end = n_steps * dt
        t0 = time.perf_counter()
        tr = mf.simulate(
            disc,
            t_end,
            dt=dt,
            stabilization=stab,
            throw=False,
            save_every=1,
            observe=strain_energy_observer(disc),
            chunk=2000,
        )
        wall = time.perf_counter() - t0
        t = np.asarray(tr.times)
        W = np.asarray(tr.observed)
        win = int(round(4 * period / tr.dt))
        first = 2 * np.mean(W[(t >= 1.0)][:win])
        ok = np.isfinite(W)
        last_t = float(t[ok][-1])
        Wk = W[ok]
        tail = 2 * np.mean(Wk[-win:]) if len(Wk) > win else float("nan")
        blow = int(tr.failed_step)
        rows.append(
            {
                "scene": "impulse_bar",
                "k": k,
                "weights": w,
                "stabilization": stab,
                "n": disc.n,
                "dt": tr.dt,
                "n_steps": tr.n_steps,
                "t_end": t_end,
                "result": int(tr.result),
                "blowup_time": blow * tr.dt if blow >= 0 else "",
                "energy_first": first,
                "energy_last": tail,
                "last_finite_t": last_t,
                "energy_ratio": tail / first,
                "wall_s": wall,
            }
        )
        print(
            f"  long bar n={disc.n} k={k} {w} {stab}: {tr.n_steps} steps dt={tr.dt:.4g} "
            f"result={int(tr.result)} blow-up t={blow * tr.dt if blow >= 0 else None} "
            f"energy first {first:.4g} last {tail:.4g} (ratio {tail / first:.3g}) "
            f"{wall:.0f} s",
            flush=True,
        )


def annulus_energy(disc):
    """``(observe, energy_of_frames, exact_energy)`` for the annulus: strain energy (as above)
    plus kinetic energy from central differences of saved frames; the exact history is the
    same discrete energy of the exact field."""
    from mfpm_jax.scenes import _exact

    W_of = strain_energy_observer(disc)
    vol = jnp.asarray(
        mf.voronoi_volumes(np.asarray(disc.points), np.asarray(disc.normals))
        if disc.volumes is None
        else disc.volumes
    )
    rho = float(disc.problem.material.rho)
    x = disc.points

    def energy(W, U, dt):
        V = (U[2:] - U[:-2]) / (2 * dt)
        return W[1:-1] + 0.5 * rho * np.einsum("n,tnc->t", np.asarray(vol), V**2)

    def exact(t):
        u, v = _exact.annulus_displacement(x, t), _exact.annulus_velocity(x, t)
        return float(W_of(t, u)) + 0.5 * rho * float(jnp.sum(vol[:, None] * v**2))

    return (lambda t, u: (W_of(t, u), u)), energy, exact


def long_run_annulus(configs, n, n_steps, rows):
    """The forced annulus for n_steps: energy against the exact history over the first and
    the last period, and the time to blow-up if any."""
    from mfpm_jax.scenes import _exact

    for k, w, stab in configs:
        sc = mf.scenes.annulus(n=n)
        disc = mf.discretize(sc.problem, k=k, weights=w)
        observe, energy, exact = annulus_energy(disc)
        dt = 0.9 * mf.critical_dt(disc, stabilization=stab)
        t0 = time.perf_counter()
        tr = mf.simulate(
            disc,
            n_steps * dt,
            dt=dt,
            stabilization=stab,
            throw=False,
            save_every=1,
            v0=lambda x: _exact.annulus_velocity(x, 0.0),
            observe=observe,
            chunk=2000,
        )
        wall = time.perf_counter() - t0
        W, U = (np.asarray(a) for a in tr.observed)
        E = energy(W, U, tr.dt)
        ts = np.asarray(tr.times)[1:-1]
        per = int(round(1.0 / tr.dt))
        devs = []
        for sl in (slice(0, per), slice(len(E) - per, len(E))):
            E_ex = np.array([exact(float(t)) for t in ts[sl]])
            devs.append(float(np.max(np.abs(E[sl] - E_ex)) / E_ex.max()))
        blow = int(tr.failed_step)
        rows.append(
            {
                "scene": "annulus",
                "k": k,
                "weights": w,
                "stabilization": stab,
                "n": disc.n,
                "dt": tr.dt,
                "n_steps": tr.n_steps,
                "t_end": n_steps * dt,
                "result": int(tr.result),
                "blowup_time": blow * tr.dt if blow >= 0 else "",
                "energy_dev_first": devs[0],
                "energy_dev_last": devs[1],
                "wall_s": wall,
            }
        )
        print(
            f"  long annulus n={disc.n} k={k} {w} {stab}: {tr.n_steps} steps dt={tr.dt:.4g} "
            f"result={int(tr.result)} blow-up t={blow * tr.dt if blow >= 0 else None} "
            f"energy deviation first {devs[0]:.3g} last {devs[1]:.3g} {wall:.0f} s",
            flush=True,
        )


def mixes(rows, path):
    """Boundary mixes x float64/float32 on the bar (n = 156) and the annulus (n = 270), at the
    default k / kernel weights, structured and jitter 0.2: growth plain and with Caughey."""
    variants = {
        "impulse_bar": {
            "scene (clamp + traction)": None,
            "all displacement": {
                1: mf.Displacement(0.0),
                2: mf.Displacement(0.0),
                3: mf.Displacement(0.0),
            },
            "symmetry sides": {1: mf.Displacement(0.0), 2: mf.Symmetry(), 3: mf.Traction(0.0)},
        },
        "annulus": {
            "scene (displacement, traction, symmetry)": None,
            "all displacement": {t: mf.Displacement(0.0) for t in (1, 2, 3, 4)},
            "traction both arcs": {
                1: mf.Traction(0.0),
                2: mf.Traction(0.0),
                3: mf.Symmetry(),
                4: mf.Symmetry(),
            },
        },
    }
    sizes = {"impulse_bar": 156, "annulus": 270}
    for x64 in (True, False):
        jax.config.update("jax_enable_x64", x64)
        try:
            for name, vs in variants.items():
                for jit in (0.0, 0.2):
                    sc = SCENES[name](n=sizes[name], jitter=jit)
                    k, w = sc.options()["k"], sc.options()["weights"]
                    for label, bcs in vs.items():
                        p = sc.problem
                        prob = p if bcs is None else mf.Problem(p.cloud, p.material, bcs)
                        disc = mf.discretize(prob, k=k, weights=w)
                        g0 = mf.stability.spectrum(disc, stabilization=None).growth_rate
                        g1 = mf.stability.spectrum(disc, stabilization="caughey").growth_rate
                        rows.append(
                            {
                                "scene": name,
                                "n": disc.n,
                                "layout": f"jitter {jit}",
                                "k": k,
                                "weights": w,
                                "bcs": label,
                                "dtype": "float64" if x64 else "float32",
                                "growth_none": g0,
                                "growth_caughey": g1,
                            }
                        )
                        print(
                            f"  {name} jitter {jit} {label:40s} {'f64' if x64 else 'f32'} "
                            f"growth plain {g0:.3g} caughey {g1:.3g}",
                            flush=True,
                        )
                        write(path, rows)
        finally:
            jax.config.update("jax_enable_x64", True)


def write(path, rows):
    keys = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    with open(path, "w", newline="") as f:
        wr = csv.DictWriter(f, keys)
        wr.writeheader()
        wr.writerows(rows)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--parts", default="spectra,mixes,accuracy,long")
    args = ap.parse_args()
    RESULTS.mkdir(exist_ok=True)
    parts = args.parts.split(",")
    lay_all = ("structured", "jitter_0.1", "jitter_0.2", "jitter_0.3", "random")
    hyper = {(13, "kernel"), (9, "voronoi")}
    # (k, weights) pairs: k = 9 and 13 with every weighting; the minimum k = 6 and k = 20 (~3x
    # the 6 unknowns) with voronoi and kernel. Compiles per shape dominate the cost (~10 s each
    # on the shared 2 cores), which is what bounds this grid.
    pairs = [(k, w) for k in (9, 13) for w in ("voronoi", "unit", "kernel")]
    pairs_ext = [(k, w) for k in (6, 20) for w in ("voronoi", "kernel")]
    two = ("structured", "jitter_0.2")
    if args.quick:
        cases = [
            ("impulse_bar", 150, two, [(9, "kernel"), (13, "kernel")], {(13, "kernel")}),
            ("annulus", 250, two, [(9, "voronoi"), (13, "kernel")], set()),
        ]
        ann_cfg, bar_cfg = [(13, "kernel", "caughey")], [(9, "kernel", "caughey")]
        ann_ns, bar_ns = (250, 500), (300,)
        long_cfg, long_n, long_steps = [(9, "kernel", "caughey")], 150, 20000
        ann_long, ann_long_n = [(13, "kernel", "caughey")], 270
    else:
        # the default-criterion cases first (two resolutions, structured and jitter 0.2)
        core = [(9, "voronoi"), (9, "kernel"), (13, "kernel")]
        rest = [p for p in pairs if p not in core]
        cases = [
            ("impulse_bar", 150, two, core, hyper),
            ("annulus", 250, two, core, hyper),
            ("impulse_bar", 300, two, core, hyper),
            ("annulus", 500, two, core, hyper),
            ("impulse_bar_3d", 250, two, [(19, "voronoi"), (19, "kernel"), (27, "kernel")], set()),
            ("impulse_bar", 150, lay_all[2:], core, set()),
            ("annulus", 250, lay_all[2:], core, set()),
            ("impulse_bar", 150, lay_all, rest, set()),
            ("annulus", 250, lay_all, rest, set()),
            ("impulse_bar", 150, two, pairs_ext, set()),
            ("annulus", 250, two, pairs_ext, set()),
        ]
        cases = [
            c
            if c[2] != lay_all[2:]
            else (c[0], c[1], ("jitter_0.1", "jitter_0.3", "random"), c[3], c[4])
            for c in cases
        ]
        ann_cfg = [
            (9, "voronoi", "none"),
            (13, "kernel", "none"),
            (13, "kernel", "rayleigh"),
            (13, "kernel", "caughey"),
            (13, "kernel", "hyperviscosity"),
        ]
        bar_cfg = [
            (9, "voronoi", "none"),
            (9, "kernel", "none"),
            (9, "kernel", "caughey"),
            (13, "kernel", "caughey"),
            (13, "kernel", "rayleigh"),
        ]
        ann_ns, bar_ns = (250, 500, 1000, 2000), (460, 1100, 1900)
        long_cfg = [
            (9, "kernel", "none"),
            (9, "kernel", "caughey"),
            (13, "kernel", "none"),
            (13, "kernel", "caughey"),
            (13, "kernel", "rayleigh"),
        ]
        long_n, long_steps = 300, 100000
        ann_long, ann_long_n = [(13, "kernel", "none"), (13, "kernel", "caughey")], 510
    t_all = time.perf_counter()
    if "spectra" in parts:
        print("spectra", flush=True)
        rows = []
        keep = {
            ("impulse_bar", "jitter_0.2", 13, "kernel"): None,
            ("annulus", "jitter_0.2", 13, "kernel"): None,
        }
        n_core = 2 if args.quick else 4
        spectra(cases[:n_core], rows, keep, RESULTS / "stability.csv")
        plot_spectra(keep, RESULTS / "stability_spectra.png")
        spectra(cases[n_core:], rows, keep, RESULTS / "stability.csv")
    if "accuracy" in parts:
        print("accuracy and cost", flush=True)
        rows = []
        accuracy(ann_cfg, bar_cfg, ann_ns, bar_ns, rows)
        write(RESULTS / "stability_accuracy.csv", rows)
    if "mixes" in parts:
        print("boundary mixes and float32", flush=True)
        mixes([], RESULTS / "stability_mixes.csv")
    if "long" in parts:
        print("long run", flush=True)
        rows = []
        long_run(long_cfg, long_n, long_steps, rows)
        write(RESULTS / "stability_longrun.csv", rows)
        long_run_annulus(ann_long, ann_long_n, long_steps, rows)
        write(RESULTS / "stability_longrun.csv", rows)
    print(f"total {time.perf_counter() - t_all:.0f} s")


if __name__ == "__main__":
    main()
