"""Operator build time of the Taylor orders 2, 3 and 4 through the public path.

For each (dim, N) a grid on the unit square/cube jittered by 0.2 h gets the default stencils of
each order (``STENCIL_K``: larger on the boundary), and ``mf.operators`` builds every first and
second derivative. Reported per order, with order 2 as the same-run baseline:

* ``cold``: the first call (JIT compile + run), wall and process CPU seconds;
* ``warm``: the median of 3 further calls, wall and process CPU seconds;
* ``ratio``: warm time over order 2's warm time at the same (dim, N);
* ``peak_rss_gb``: the process's peak resident memory so far.

    python benchmarks/high_order.py                      # 2D 1e5, 2D 1e6, 3D 1e5
    python benchmarks/high_order.py --cases 2:100000     # one case
    python benchmarks/high_order.py --kernels            # the row kernels on one block each
    python benchmarks/high_order.py --profile            # order-4 kernel time by stage
    python benchmarks/high_order.py --spectra impulse_bar:300 annulus:300

Writes ``benchmarks/results/high_order_build.csv``. ``--kernels`` compiles and runs the row
kernels on one block of jittered interior rows each (the kernel's own block size, unit volumes,
kernel weights, every derivative), in process CPU seconds per row: order 2's entry-unrolled
``_build_block``; at orders 3 and 4 the batched ``_build_block_dense`` in float64 and float32
and, as a same-run reference, the kernel it replaced (einsum moments, LAPACK Cholesky and
``triangular_solve``). ``--profile`` splits the order-4 kernels' time into monomials, moments,
Cholesky, inverse and outputs (2D K = 37, 3D K = 90).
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
        warm, warm_cpu = [], []
        for _ in range(3):
            t, c = time.perf_counter(), cpu()
            build(points, nbr, mask, order)
            warm.append(time.perf_counter() - t)
            warm_cpu.append(cpu() - c)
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
                "warm_cpu_s": statistics.median(warm_cpu),
                "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
            }
        )
        jax.clear_caches()
    base = next(r["warm_s"] for r in rows if r["order"] == orders[0])
    for r in rows:
        r["ratio"] = r["warm_s"] / base
        print(
            f"  {dim}D N={r['n']:8d} order {r['order']} k={r['k']}/{r['k_boundary']} "
            f"K={r['K']:3d} cold {r['cold_s']:7.2f}s (cpu {r['cold_cpu_s']:6.2f}s) "
            f"warm {r['warm_s']:7.3f}s (cpu {r['warm_cpu_s']:6.2f}s) x{r['ratio']:.2f} vs order "
            f"{orders[0]}, peak rss {r['peak_rss_gb']:.1f} GB",
            flush=True,
        )
    return rows


# One realistic row block per case: (dim, order, K). Each kernel runs on the rows of its own
# block size (_block_rows at order 2, _dense_block_rows at orders 3 and 4).
KERNEL_CASES = ((2, 2, 21), (2, 3, 30), (2, 4, 37), (3, 3, 80), (3, 4, 90))


def kernel_block(dim, k, rows, dtype=np.float64):
    """Centres, neighbour positions and unit weights of ``rows`` jittered interior rows."""
    import jax.numpy as jnp

    points, _ = cloud({2: 40000, 3: 27000}[dim], dim)
    nbr, mask = mf.neighbours(points, k)
    s = len(points) // 2
    nbr, mask = nbr[s : s + rows, :k], mask[s : s + rows, :k]
    x = jnp.asarray(points, dtype)
    w = jnp.where(jnp.asarray(mask), 1.0, 0.0).astype(dtype).at[:, 0].set(0.0)
    return x[nbr[:, 0]], x[nbr], w


def previous_dense(centres, nbr_points, w, *, names, variant, kernel, order):
    """The order-3/4 kernel this branch replaced: einsum moments over stacked monomials,
    batched LAPACK Cholesky and ``triangular_solve`` for L^-1 (same-run reference)."""
    import jax.numpy as jnp

    from mfpm_jax import _operators as O

    dim = centres.shape[-1]
    k = nbr_points.shape[1]
    terms = O.unknowns(dim, variant, order)
    alphas = [O._alpha(u, dim) for u in terms]
    m = len(terms)
    h, w, d = O._scaled_offsets(centres, nbr_points, w, kernel)
    W = jnp.stack(O._monomials(d / h[:, None, None], alphas), axis=-1)
    B = w[..., None] * W
    M = jnp.einsum("rka,rkb->rab", B, W)
    diag = jnp.diagonal(M, axis1=1, axis2=2)
    dg = 1.0 / jnp.sqrt(jnp.where(diag > 0, diag, 1.0))
    S = M * dg[:, :, None] * dg[:, None, :]
    L = jnp.linalg.cholesky(S + 1e-14 * jnp.eye(m, dtype=S.dtype))
    eye = jnp.broadcast_to(jnp.eye(m, dtype=S.dtype), S.shape)
    X = jax.lax.linalg.triangular_solve(L, eye, left_side=True, lower=True)
    sel = np.array([terms.index(u) for u in names])
    minv = jnp.einsum("rqa,rqb->rab", X[:, :, sel], X) * dg[:, sel, None] * dg[:, None, :]
    scale = jnp.stack([h ** sum(alphas[i]) / O._factorial(alphas[i]) for i in sel], axis=-1)
    g = jnp.einsum("rab,rkb->rak", minv / scale[:, :, None], B)
    col0 = jnp.arange(k) == 0
    out = {}
    for j, u in enumerate(names):
        gu = g[:, j]
        if variant == "mfpm":
            gu = gu - jnp.where(col0, jnp.sum(gu, axis=1)[:, None], 0.0)
        out[u] = gu
    return out, h, 1.0 / jnp.sum(X * X, axis=(1, 2))


def _interleaved(fns, args, reps):
    """Compile CPU and per-run CPU times (min, median over ``reps``) of jitted ``fns``,
    run in turn so that a loaded machine slows them alike."""
    comps, compile_cpu = [], []
    for f, a in zip(fns, args):
        c0 = cpu()
        comps.append(jax.jit(f).lower(*a).compile())
        compile_cpu.append(cpu() - c0)
        jax.block_until_ready(comps[-1](*a))
    runs = [[] for _ in fns]
    for _ in range(reps):
        for c, a, r in zip(comps, args, runs):
            c0 = cpu()
            jax.block_until_ready(c(*a))
            r.append(cpu() - c0)
    return compile_cpu, [(min(r), statistics.median(r)) for r in runs]


def kernels(orders, reps=15):
    """Row kernels on one block each: compile CPU and run CPU per row (min / median)."""
    import jax.numpy as jnp

    from mfpm_jax import _operators as O

    for dim, order, k in KERNEL_CASES:
        if order not in orders:
            continue
        names = mf.derivative_names(dim)
        m = len(O.unknowns(dim, "mfpm", order))
        rows = O._block_rows(k) if order == 2 else O._dense_block_rows(k, m)
        part = lambda fn: (
            lambda a, b, c, fn=fn: fn(
                a, b, c, names=names, variant="mfpm", kernel=True, order=order
            )
        )
        if order == 2:
            cases = [("unrolled", part(O._build_block), jnp.float64)]
        else:
            cases = [
                ("previous", part(previous_dense), jnp.float64),
                ("batched", part(O._build_block_dense), jnp.float64),
                ("batched f32", part(O._build_block_dense), jnp.float32),
            ]
        args = [kernel_block(dim, k, rows, dt) for _, _, dt in cases]
        comp, run = _interleaved([f for _, f, _ in cases], args, reps)
        for (label, _, _), cc, (lo, med) in zip(cases, comp, run):
            print(
                f"  {dim}D order {order} K={k:3d} rows={rows:5d} {label:12s} compile cpu "
                f"{cc:5.2f}s  run cpu {lo / rows * 1e6:7.2f} us/row (median "
                f"{med / rows * 1e6:7.2f})",
                flush=True,
            )


def profile(reps=15):
    """Where the order-4 kernel's time goes on one block: each stage is a jitted prefix of
    the kernel (same inputs), timed in turn; a stage's cost is its prefix minus the one
    before (process CPU per row, minima over ``reps``)."""
    import jax.numpy as jnp

    from mfpm_jax import _operators as O

    def prefixes(dim, order, names, previous):
        terms = O.unknowns(dim, "mfpm", order)
        alphas = [O._alpha(u, dim) for u in terms]

        def run(c, nb, w, upto):
            h, w, d = O._scaled_offsets(c, nb, w, True)
            if previous:
                W = jnp.stack(O._monomials(d / h[:, None, None], alphas), axis=-1)
                B, exps = w[..., None] * W, alphas
            else:
                W, exps = O._graded_monomials(jnp.swapaxes(d / h[:, None, None], 1, 2), order)
                B = w[:, None, :] * W
            if upto == "monomials":
                return h, W, B
            M = jnp.einsum("rka,rkb->rab" if previous else "rak,rbk->rab", B, W)
            if upto == "moments":
                return h, B, M
            dg = 1.0 / jnp.sqrt(jnp.diagonal(M, axis1=1, axis2=2))
            S = M * dg[:, :, None] * dg[:, None, :]
            L = jnp.linalg.cholesky(S + 1e-14 * jnp.eye(len(exps), dtype=S.dtype))
            if upto == "cholesky":
                return h, B, dg, L
            if previous:
                eye = jnp.broadcast_to(jnp.eye(len(exps), dtype=S.dtype), S.shape)
                X = jax.lax.linalg.triangular_solve(L, eye, left_side=True, lower=True)
            else:
                X = O._lower_inverse(L)
            return h, B, dg, X

        full = previous_dense if previous else O._build_block_dense
        stages = [
            (s, lambda c, nb, w, s=s: run(c, nb, w, s))
            for s in ("monomials", "moments", "cholesky", "inverse")
        ]
        stages.append(
            (
                "outputs",
                lambda c, nb, w: full(c, nb, w, names=names, variant="mfpm", kernel=True, order=4),
            )
        )
        return stages

    for dim, k in ((2, 37), (3, 90)):
        names = mf.derivative_names(dim)
        m = len(O.unknowns(dim, "mfpm", 4))
        rows = O._dense_block_rows(k, m)
        args = kernel_block(dim, k, rows)
        for previous in (True, False):
            stages = prefixes(dim, 4, names, previous)
            _, run = _interleaved([f for _, f in stages], [args] * len(stages), reps)
            before, parts = 0.0, []
            for (label, _), (lo, _) in zip(stages, run):
                parts.append(f"{label} {(lo - before) / rows * 1e6:6.2f}")
                before = lo
            print(
                f"  {dim}D order 4 K={k} rows={rows} {'previous' if previous else 'batched'}: "
                + ", ".join(parts)
                + f"; total {before / rows * 1e6:6.2f} us/row",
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
    ap.add_argument("--out", default=CSV_PATH, help="CSV of the build table")
    ap.add_argument("--kernels", action="store_true", help="compare the row kernels")
    ap.add_argument("--profile", action="store_true", help="order-4 kernel time by stage")
    ap.add_argument("--spectra", nargs="*", help="SCENE:N ... spectra per order")
    args = ap.parse_args(argv)
    orders = [int(v) for v in args.orders.split(",")]
    if args.kernels:
        return kernels(orders)
    if args.profile:
        return profile()
    if args.spectra:
        return spectra(args.spectra, orders)
    rows = []
    for c in args.cases.split(","):
        dim, n = c.split(":")
        rows += case(int(dim), int(float(n)), orders)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
