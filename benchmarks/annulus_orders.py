"""The annulus (2D dynamics) at Taylor orders 2, 3 and 4: error per unknown and CPU per run.

Each run is ``mf.scenes.annulus(n=n).run(order=p)`` with the scene's defaults (k measured at
order 2, the library's default stencils at orders 3 and 4; default Caughey damping; dt from
the critical step). Prints the error, step count and process CPU of each run and the fitted
rate in h ~ N^(-1/2) (benchmarks/README.md, "High-order operators").

    python benchmarks/annulus_orders.py --orders 2,3,4 --n 500,1000,2000
"""

import argparse
import resource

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
    args = ap.parse_args()
    sizes = [int(n) for n in args.n.split(",")]
    for order in (int(p) for p in args.orders.split(",")):
        ns, es = [], []
        for n in sizes:
            c0 = cpu()
            rep = mf.scenes.annulus(n=n).run(order=order)
            ns.append(rep.n_particles)
            es.append(rep.errors["displacement_l2"])
            print(
                f"order {order} N {rep.n_particles} k {rep.k} displacement_l2 {es[-1]:.3e} "
                f"steps {rep.n_steps} dt {rep.dt:.3e} stable {rep.stable} cpu {cpu() - c0:.1f} s",
                flush=True,
            )
        if len(ns) > 1:
            rate = np.polyfit(np.log(np.asarray(ns, float) ** -0.5), np.log(es), 1)[0]
            print(f"order {order}: fitted rate {rate:.2f} over N = {ns}", flush=True)


if __name__ == "__main__":
    main()
