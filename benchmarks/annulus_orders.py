"""A dynamic scene (the annulus, or the impulse bar) at Taylor orders 2, 3 and 4: error per
unknown and CPU per run.

Each run is ``mf.scenes.annulus(n=n).run(order=p)`` with the scene's defaults (k measured at
order 2, the library's default stencils at orders 3 and 4; default Caughey damping; dt from
the critical step). Prints the error, step count and process CPU of each run and the fitted
rate in h ~ N^(-1/dim) (benchmarks/README.md, "High-order operators").

    python benchmarks/annulus_orders.py --orders 2,3,4 --n 500,1000,2000
    python benchmarks/annulus_orders.py --orders 2,4 --n 1000,2000,4000,8000 --warm
    python benchmarks/annulus_orders.py --scene impulse_bar --orders 2,4 --n 1000,2000,4000,8000 \\
        --warm

``--warm`` also times a warm repeat of each run in the same process: a second
``scene.discretize`` (the operator kernels compiled) plus a second simulate on the first
discretisation (its step compiled, its critical step cached), wall seconds; and prints, per
order, the warm time each error level costs (log-log interpolation between the sizes).
"""

import argparse
import resource
import time

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import mfpm_jax as mf  # noqa: E402


def cpu():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--orders", default="2,3,4")
    ap.add_argument("--n", default="500,1000,2000")
    ap.add_argument("--warm", action="store_true", help="also time a warm repeat of each run")
    ap.add_argument("--jitter", type=float, default=0.0, help="interior jitter (units of h)")
    ap.add_argument(
        "--scene",
        default="annulus",
        choices=("annulus", "impulse_bar", "impulse_bar_3d"),
        help="the dynamic scene (error: displacement_l2 for the annulus, stress_max for the bar)",
    )
    args = ap.parse_args()
    sizes = [int(n) for n in args.n.split(",")]
    curves = {}
    key = "displacement_l2" if args.scene == "annulus" else "stress_max"
    for order in (int(p) for p in args.orders.split(",")):
        ns, es, ws = [], [], []
        for n in sizes:
            c0 = cpu()
            scene = getattr(mf.scenes, args.scene)(n=n, jitter=args.jitter)
            rep = scene.run(order=order)
            ns.append(rep.n_particles)
            es.append(rep.errors[key])
            warm = ""
            if args.warm:
                opts = scene.options(order=order)
                t0 = time.perf_counter()
                scene.discretize(order=order)
                t1 = time.perf_counter()
                traj = mf.simulate(  # as simulate_scene calls it, without the scoring
                    rep.disc,
                    opts["t_end"],
                    dt=opts.get("dt"),
                    save_every=opts.get("save_every") or 1,
                    throw=False,
                    stabilization=opts.get("stabilization"),
                    **scene.simulate_kwargs(rep.disc, False),
                )
                jax.block_until_ready(traj.result)
                t2 = time.perf_counter()
                ws.append(t2 - t0)
                warm = f" warm {t2 - t0:.2f} s (discretize {t1 - t0:.2f}, simulate {t2 - t1:.2f})"
            print(
                f"order {order} N {rep.n_particles} k {rep.k} {key} {es[-1]:.3e} "
                f"steps {rep.n_steps} dt {rep.dt:.3e} stable {rep.stable} cpu {cpu() - c0:.1f} s"
                + warm,
                flush=True,
            )
        if len(ns) > 1:
            rate = np.polyfit(np.log(np.asarray(ns, float) ** (-1 / rep.disc.dim)), np.log(es), 1)[
                0
            ]
            print(f"order {order}: fitted rate {rate:.2f} over N = {ns}", flush=True)
        curves[order] = (es, ws)
    if args.warm:
        targets = (3e-3, 1e-3, 5e-4, 3e-4) if args.scene == "annulus" else (0.1, 5e-2, 2e-2)
        for target in targets:
            row = []
            for order, (es, ws) in curves.items():
                le, lw = np.log(es[::-1]), np.log(ws[::-1])  # errors ascending
                t = (
                    np.exp(np.interp(np.log(target), le, lw))
                    if le[0] <= np.log(target) <= le[-1]
                    else None
                )
                row.append(f"order {order}: " + (f"{t:.2f} s" if t else "out of range"))
            print(f"warm time to {key} {target:g}: " + ", ".join(row), flush=True)


if __name__ == "__main__":
    main()
