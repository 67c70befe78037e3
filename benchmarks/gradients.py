"""Gradient benchmark: cost of jax.grad relative to the forward solve, checkpointed memory, and
vmap sweeps against Python loops.

1. Statics (Kirsch, k = 21, kernel weights): warm jitted forward ``loss(E, nu)`` (assembly, one
   fresh LU, solve) against warm jitted ``value_and_grad`` of the same loss (the adjoint solve
   reuses the LU), and a gradient with respect to every particle position through
   ``disc.with_points`` (weights recomputed, so their VJP is included). Every timed call uses
   new parameter values, so no factorisation is reused across calls. Medians of 3.
2. Dynamics (impulse bar, n = 400, k = 9): forward and gradient of a loss on a one-sensor record
   for 1e3 and 1e4 steps, plain scan against the sqrt-checkpointed scan: wall time and XLA's
   temporary buffer size (``compiled.memory_analysis().temp_size_in_bytes``, the peak working
   memory of the compiled program beyond its inputs and outputs).
3. vmap over 64 values of E against a Python loop of 64 calls: statics (Kirsch) and dynamics
   (bar, 1e3 steps).

    python benchmarks/gradients.py           # -> results/gradients.csv
    python benchmarks/gradients.py --quick   # smaller sizes, about a minute
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import mfpm_jax as mf  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")
FIELDS = ["case", "n", "n_steps", "variant", "t_forward", "t_gradient", "ratio", "temp_mb"]


def median_time(f, args_list):
    ts = []
    for a in args_list:
        t = time.perf_counter()
        jax.block_until_ready(f(*a))
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def statics(n, positions):
    scene = mf.scenes.kirsch(n=n)
    disc = mf.discretize(scene.problem, k=21, weights="kernel")
    m0 = scene.problem.material

    def loss(E, nu):
        u = mf.solve_static(disc, material=dataclasses.replace(m0, E=E, nu=nu)).displacement
        return jnp.sum(u**2)

    fwd, vg = jax.jit(loss), jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
    jax.block_until_ready(fwd(1e5, 0.33))
    jax.block_until_ready(vg(1.01e5, 0.33))
    vals = [(1e5 * (1 + 1e-3 * i), 0.33) for i in range(1, 4)]
    tf = median_time(fwd, vals)
    tg = median_time(vg, [(E * 1.0001, nu) for E, nu in vals])
    rows = [
        dict(
            case="statics E,nu",
            n=disc.n,
            n_steps=0,
            variant="adjoint",
            t_forward=tf,
            t_gradient=tg,
            ratio=tg / tf,
            temp_mb="",
        )
    ]
    if positions:
        x0 = jnp.asarray(disc.points)

        def ploss(x):
            return jnp.sum(mf.solve_static(disc.with_points(x)).displacement ** 2)

        pf, pg = jax.jit(ploss), jax.jit(jax.value_and_grad(ploss))
        jax.block_until_ready(pf(x0))
        jax.block_until_ready(pg(x0 * (1 + 1e-9)))
        xs = [(x0 * (1 + 1e-9 * i),) for i in range(2, 5)]
        tf2 = median_time(pf, xs)
        tg2 = median_time(pg, [(x * (1 + 1e-10),) for (x,) in xs])
        rows.append(
            dict(
                case="statics positions",
                n=disc.n,
                n_steps=0,
                variant="adjoint",
                t_forward=tf2,
                t_gradient=tg2,
                ratio=tg2 / tf2,
                temp_mb="",
            )
        )
    return rows


def bar_setup(n):
    scene = mf.scenes.impulse_bar(n=n)
    disc = mf.discretize(scene.problem, k=9)
    sensor = int(mf.inverse.nearest(disc, [[0.5, 0.1]])[0])
    return disc, scene.problem.material, sensor, float(mf.critical_dt(disc, stabilization=None))


def dynamics(n, steps_list):
    disc, m0, sensor, dtc = bar_setup(n)
    rows = []
    for n_steps in steps_list:
        dt = min(3.0 / n_steps, 0.9 * dtc)
        t_end = dt * n_steps
        for ck in (False, True):

            def loss(E, ck=ck):
                tr = mf.simulate(
                    disc,
                    t_end,
                    dt=dt,
                    material=dataclasses.replace(m0, E=E),
                    observe=lambda t, u: u[sensor, 0],
                    checkpoint=ck,
                    stabilization=None,
                )
                return jnp.sum(tr.observed**2)

            g = jax.jit(jax.grad(loss)).lower(m0.E).compile()
            f = jax.jit(loss).lower(m0.E).compile()
            tf = median_time(f, [(m0.E * (1 + 1e-3 * i),) for i in range(3)])
            tg = median_time(g, [(m0.E * (1 + 1e-3 * i),) for i in range(3)])
            rows.append(
                dict(
                    case="dynamics E",
                    n=disc.n,
                    n_steps=n_steps,
                    variant="checkpointed" if ck else "plain",
                    t_forward=tf,
                    t_gradient=tg,
                    ratio=tg / tf,
                    temp_mb=g.memory_analysis().temp_size_in_bytes / 1e6,
                )
            )
            print(rows[-1], flush=True)
    return rows


def sweeps(n_static, n_bar, n_steps, n_values=64):
    rows = []
    scene = mf.scenes.kirsch(n=n_static)
    disc = mf.discretize(scene.problem, k=21, weights="kernel")
    m0 = scene.problem.material
    f = jax.jit(
        lambda E: jnp.sum(
            mf.solve_static(disc, material=dataclasses.replace(m0, E=E)).displacement ** 2
        )
    )
    Es = jnp.linspace(0.5e5, 1.5e5, n_values)
    vf = jax.jit(jax.vmap(f))
    jax.block_until_ready(vf(Es * 1.01))
    jax.block_until_ready(f(1.2e5))
    tv = median_time(vf, [(Es * (1 + 1e-4 * i),) for i in range(3)])
    tl = median_time(lambda E: [f(e) for e in E], [(Es * (1 + 1e-4 * i),) for i in range(1)])
    rows.append(
        dict(
            case="statics vmap 64 E",
            n=disc.n,
            n_steps=0,
            variant="vmap vs loop",
            t_forward=tl,
            t_gradient=tv,
            ratio=tl / tv,
            temp_mb="",
        )
    )
    disc, m0, sensor, dtc = bar_setup(n_bar)
    dt = min(3.0 / n_steps, 0.9 * dtc)

    def run(E):
        tr = mf.simulate(
            disc,
            dt * n_steps,
            dt=dt,
            material=dataclasses.replace(m0, E=E),
            observe=lambda t, u: u[sensor, 0],
            stabilization=None,
        )
        return jnp.sum(tr.observed**2)

    g = jax.jit(run)
    vg = jax.jit(jax.vmap(run))
    Es = jnp.linspace(100.0, 150.0, n_values)
    jax.block_until_ready(vg(Es))
    jax.block_until_ready(g(110.0))
    tv = median_time(vg, [(Es * (1 + 1e-4 * i),) for i in range(3)])
    tl = median_time(lambda E: [g(e) for e in E], [(Es,)])
    rows.append(
        dict(
            case="dynamics vmap 64 E",
            n=disc.n,
            n_steps=n_steps,
            variant="vmap vs loop",
            t_forward=tl,
            t_gradient=tv,
            ratio=tl / tv,
            temp_mb="",
        )
    )
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument(
        "--parts",
        default="statics,dynamics,sweeps",
        help="comma-separated subset of statics,dynamics,sweeps",
    )
    ap.add_argument(
        "--statics-n",
        type=int,
        nargs="*",
        default=None,
        help="particle counts for the statics part (default 1e4 1e5)",
    )
    a = ap.parse_args()
    parts = a.parts.split(",")
    rows = []
    if "statics" in parts:
        for n in a.statics_n or ((2000,) if a.quick else (10_000, 100_000)):
            new = statics(n, positions=n <= 10_000)
            rows += new
            for r in new:
                print(r, flush=True)
    if "dynamics" in parts:
        rows += dynamics(400, (300, 1000) if a.quick else (1000, 10_000))
    if "sweeps" in parts:
        rows += sweeps(
            800 if a.quick else 2000, 400, 300 if a.quick else 1000, 8 if a.quick else 64
        )
    os.makedirs(RESULTS, exist_ok=True)
    tag = "quick" if a.quick else "_".join(parts) if len(parts) < 3 else ""
    path = os.path.join(RESULTS, f"gradients{'_' + tag if tag else ''}.csv")
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, FIELDS)
        w.writeheader()
        w.writerows(rows)
    print("\n| case | N | steps | variant | forward s | gradient s | ratio | temp MB |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        tm = f"{r['temp_mb']:.1f}" if r["temp_mb"] != "" else ""
        print(
            f"| {r['case']} | {r['n']} | {r['n_steps']} | {r['variant']} | "
            f"{r['t_forward']:.3g} | {r['t_gradient']:.3g} | {r['ratio']:.2f} | {tm} |"
        )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
