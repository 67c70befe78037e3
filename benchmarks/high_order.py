"""Operator build time of the Taylor orders 2, 3 and 4 through the public path.

For each (dim, N) a grid on the unit square/cube jittered by 0.2 h gets the default stencils of
each order (``STENCIL_K``: larger on the boundary), and ``mf.operators`` builds every first and
second derivative. Reported per order, with order 2 as the same-run baseline:

* ``cold``: the first call (JIT compile + run), wall and process CPU seconds;
* ``warm``: the median of 3 further calls;
* ``ratio``: warm time over order 2's warm time at the same (dim, N).

    python benchmarks/high_order.py                      # 2D 1e5, 2D 1e6, 3D 1e5
    python benchmarks/high_order.py --cases 2:100000     # one case
    python benchmarks/high_order.py --kernels            # unrolled vs batched-LAPACK kernel
    python benchmarks/high_order.py --spectra impulse_bar:300 annulus:300

Writes ``benchmarks/results/high_order_build.csv``. ``--kernels`` compiles and runs both row
kernels (``_build_block``: entry-unrolled Cholesky; ``_build_block_dense``: batched LAPACK) on
one 2D block (R = 3969, jittered grid, all five derivatives), in process CPU seconds.
``--spectra`` prints the growth rate (plain and default-damped) and the damped critical step
of a dynamic scene's condensed operator at each order (``mf.stability.spectrum``).
"""

from __future__ import annotations

import argparse
import csv
import os
import resource
import statistics
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import mfpm_jax as mf  # noqa: E402
from mfpm_jax._stencils import STENCIL_K  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
CSV_PATH = os.path.join(HERE, "results", "high_order_build.csv")


def cloud(n, dim, seed=0):
    m = round(n ** (1 / dim))
    h = 1.0 / (m - 1)
    g = np.stack(np.meshgrid(*[np.linspace(0, 1, m)] * dim, indexing="ij"), -1).reshape(-1, dim)
    boundary = np.any((g < h / 2) | (g > 1 - h / 2), axis=1)
    rng = np.random.default_rng(seed)
    g[~boundary] += 0.2 * h * rng.uniform(-1, 1, ((~boundary).sum(), dim))
    return g[mf.morton_order(g)], boundary[mf.morton_order(g)]


def cpu():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def build(points, nbr, mask, order):
    ops = mf.operators(points, nbr, None, mask, order=order, kernel=True, check=False)
    return jax.block_until_ready(ops.weights)


def case(dim, n, orders):
    points, boundary = cloud(n, dim)
    rows = []
    for order in orders:
        k, kb = STENCIL_K[dim, order]
        nbr, mask = mf.neighbours(points, np.where(boundary, kb, k))
        t, c = time.perf_counter(), cpu()
        build(points, nbr, mask, order)
        cold, cold_cpu = time.perf_counter() - t, cpu() - c
        warm = []
        for _ in range(3):
            t = time.perf_counter()
            build(points, nbr, mask, order)
            warm.append(time.perf_counter() - t)
        rows.append(
            {
                "dim": dim,
                "n": len(points),
                "order": order,
                "k": k,
                "k_boundary": kb,
                "K": nbr.shape[1],
                "cold_s": cold,
                "cold_cpu_s": cold_cpu,
                "warm_s": statistics.median(warm),
            }
        )
        jax.clear_caches()
    base = next(r["warm_s"] for r in rows if r["order"] == orders[0])
    for r in rows:
        r["ratio"] = r["warm_s"] / base
        print(
            f"  {dim}D N={r['n']:8d} order {r['order']} k={r['k']}/{r['k_boundary']} "
            f"K={r['K']:3d} cold {r['cold_s']:7.2f}s (cpu {r['cold_cpu_s']:6.2f}s) "
            f"warm {r['warm_s']:7.3f}s  x{r['ratio']:.2f} vs order {orders[0]}",
            flush=True,
        )
    return rows


def kernels(orders):
    import jax.numpy as jnp

    from mfpm_jax import _operators as O

    points, boundary = cloud(3969, 2)
    x = jnp.asarray(points)
    names = ("x", "y", "xx", "yy", "xy")
    for order in orders:
        k = STENCIL_K[2, order][1] if order > 2 else 21
        nbr, mask = mf.neighbours(points, k)
        w = jnp.where(jnp.asarray(mask), 1.0, 0.0).at[:, 0].set(0.0)
        xs = x[nbr]
        for label, fn in (("unrolled", O._build_block), ("lapack", O._build_block_dense)):
            if label == "lapack" and order == 2:
                continue
            f = jax.jit(
                lambda a, b, c, fn=fn, order=order: fn(
                    a, b, c, names=names, variant="mfpm", kernel=True, order=order
                )
            )
            c0 = cpu()
            comp = f.lower(x, xs, w).compile()
            c_compile = cpu() - c0
            jax.block_until_ready(comp(x, xs, w))
            c0 = cpu()
            for _ in range(5):
                jax.block_until_ready(comp(x, xs, w))
            print(
                f"  order {order} {label:8s} K={nbr.shape[1]:3d} compile cpu {c_compile:6.2f}s "
                f"run cpu {(cpu() - c0) / 5 * 1e3:7.1f} ms",
                flush=True,
            )


def spectra(specs, orders):
    for spec in specs:
        name, n = spec.split(":")
        scene = getattr(mf.scenes, name)(n=int(n))
        for order in orders:
            disc = scene.discretize(order=order)
            plain = mf.stability.spectrum(disc, stabilization=None)
            damped = mf.stability.spectrum(disc)
            print(
                f"  {name} N={disc.n} order {order} k {disc.k_rows.min()}-"
                f"{disc.k_rows.max()}: growth plain {plain.growth_rate:.3g}, damped "
                f"{damped.growth_rate:.3g}; damped critical dt {damped.critical_dt:.4g}",
                flush=True,
            )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--cases", default="2:100000,2:1000000,3:100000", help="DIM:N,...")
    ap.add_argument("--orders", default="2,3,4")
    ap.add_argument("--kernels", action="store_true", help="compare the two row kernels")
    ap.add_argument("--spectra", nargs="*", help="SCENE:N ... spectra per order")
    args = ap.parse_args(argv)
    orders = [int(v) for v in args.orders.split(",")]
    if args.kernels:
        return kernels(orders)
    if args.spectra:
        return spectra(args.spectra, orders)
    rows = []
    for c in args.cases.split(","):
        dim, n = c.split(":")
        rows += case(int(dim), int(float(n)), orders)
    os.makedirs(os.path.dirname(CSV_PATH), exist_ok=True)
    with open(CSV_PATH, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    print(f"wrote {CSV_PATH}")


if __name__ == "__main__":
    main()
