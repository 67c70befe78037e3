"""Benchmark of the MFPM operator kernel: weight build and operator apply.

    python benchmarks/operators.py            # N = 1e4, 1e5, 1e6 in 2D (k = 12) and 3D (k = 30)
    python benchmarks/operators.py --quick    # N = 1e4 only: a smoke run (< 1 min)
    python benchmarks/operators.py --ref-kernel OLD.py   # also time another _operators.py

Writes ``benchmarks/results/operators.csv`` and prints a table. Every time is the median of
several runs (``jax.block_until_ready``), and compile time (``lower().compile()``) is reported
separately from run time. Points: uniform random in the unit box, sorted with
:func:`mfpm_jax.morton_order`; neighbour tables: plain cKDTree k-nearest tables (self first);
unit volumes (the self column has weight 0, as in :func:`mfpm_jax.operators`). float64 (x64 is
enabled here) unless a row says float32.

Sections (column ``section`` of the CSV):

* ``knn``: cKDTree build + query (``workers=-1``), reported separately from the weight build.
* ``build``: :func:`mfpm_jax._operators.build_weights` for all derivatives (inputs gathered
  beforehand), against a plain numpy batched ``np.linalg.solve`` of A_i G_i = B_i
  (A = sum_j W P^T w, B = W^T w; same scaling and row-sum correction, so the results agree to
  rounding: column ``max_rel_diff``) and a naive jitted ``jax.vmap(jnp.linalg.solve)`` of the
  same system. ``ratio`` rows hold the speed-ups.
* ``apply``: the jitted gather matvec ``sum_k w[i, k] u[nbr[i, k]]`` (one operator) and
  ``Operators.apply`` (all of them), against a scipy CSR matvec of the same operator(s), with
  the effective bandwidth (bytes that must move / time) against a large numpy copy (``memory``).
* ``order``: Morton order against random order, for the KD-tree and for the gather matvec.
"""

from __future__ import annotations

import argparse
import csv
import importlib.util
import math
import os
import platform
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.sparse as sp  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import mfpm_jax as mf  # noqa: E402
from mfpm_jax._operators import Operators, _alpha, build_weights  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
K_OF = {2: 12, 3: 30}
ROWS = []


def timed(fn, reps):
    """Median and min wall time of ``fn()`` (which must block) over ``reps`` runs."""
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), float(np.min(ts))


def timed_auto(fn, budget, lo=3, hi=7, warm=True):
    """Warm up once, then ``timed`` with as many runs as fit in ``budget`` seconds.

    ``warm=False``: nothing to warm up (plain numpy), so the first run counts as a sample."""
    t0 = time.perf_counter()
    out = fn()
    t = time.perf_counter() - t0
    reps = int(min(hi, max(lo, budget // max(t, 1e-6))))
    if warm:
        return (*timed(fn, reps), reps, out)
    ts = [t]
    for _ in range(reps - 1):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), float(np.min(ts)), reps, out


def record(
    section, method, dim, n, dtype="float64", med=None, mn=None, reps=None, compile_s=None, **extra
):
    row = {
        "section": section,
        "method": method,
        "dim": dim or "",
        "k": K_OF.get(dim, ""),
        "N": n or "",
        "dtype": dtype,
        "compile_s": "" if compile_s is None else f"{compile_s:.3f}",
        "median_s": "" if med is None else f"{med:.6g}",
        "min_s": "" if mn is None else f"{mn:.6g}",
        "reps": reps or "",
        "particles_per_s": f"{n / med:.4g}" if (n and med) else "",
    }
    row.update({k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in extra.items()})
    ROWS.append(row)
    ex = "  ".join(f"{k}={row[k]}" for k in extra if row[k] != "")
    cs = f"compile {compile_s:6.2f} s" if compile_s is not None else " " * 16
    ms = f"run {med:9.4f} s" if med is not None else " " * 15
    size = f"{dim}D N={n:<8d}" if n else " " * 12
    print(f"  {section:6s} {method:34s} {size} {dtype:8s} {cs}  {ms}  {ex}", flush=True)
    return row


def cloud(n, dim, seed=0):
    p = np.random.default_rng(seed).uniform(size=(n, dim))
    return p[mf.morton_order(p)]


def knn_table(p, k):
    _, idx = cKDTree(p).query(p, k=k, workers=-1)
    idx = idx.astype(np.int32)
    assert np.array_equal(idx[:, 0], np.arange(len(p))), "self must come first"
    return idx


def unit_weights(shape, xp=np, dtype=np.float64):
    w = np.ones(shape, dtype)
    w[:, 0] = 0.0  # self: d = 0, no contribution to the MFPM moments
    return w if xp is np else jnp.asarray(w)


def load_kernel(path):
    """``build_weights`` from another copy of ``_operators.py`` (e.g. ``git show`` of an older
    commit), imported inside the package so that its relative imports resolve."""
    spec = importlib.util.spec_from_file_location("mfpm_jax._operators_ref", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod.build_weights


# -- baselines -----------------------------------------------------------------------------------


def _scaled_system(xp, centres, nbr_points, w, dim):
    """Shared by both baselines: W [N, K, m] of the scaled offsets, 1 / alpha!, h, |alpha|."""
    alphas = [_alpha(r, dim) for r in mf.derivative_names(dim)]
    d = nbr_points - centres[:, None, :]
    r = xp.sqrt(xp.sum(d * d, axis=-1))
    h = xp.sum(r, axis=1) / xp.maximum(xp.sum((w > 0) & (r > 0), axis=1), 1)
    ds = d / h[:, None, None]
    W = xp.stack(
        [xp.prod(xp.stack([ds[..., c] ** a[c] for c in range(dim)]), axis=0) for a in alphas],
        axis=-1,
    )
    cinv = np.array([1.0 / np.prod([math.factorial(c) for c in a]) for a in alphas])
    hpow = np.array([sum(a) for a in alphas])
    return W, cinv, h, hpow, w / xp.max(w, axis=1, keepdims=True)


def numpy_weights(centres, nbr_points, w, dim):
    """Plain numpy: A_i = sum_j W P^T w, B_i = W^T w, G_i = solve(A_i, B_i) (batched LAPACK).

    Returns ``[N, m, K]`` weights: the same as build_weights (scaled back by h^|alpha|, rows
    corrected to sum to zero)."""
    W, cinv, h, hpow, w = _scaled_system(np, centres, nbr_points, w, dim)
    WB = W * w[..., None]  # [N, K, m]
    A = np.einsum("nka,nkb->nab", WB, W * cinv)  # A = M C, P = C W
    G = np.linalg.solve(A, WB.transpose(0, 2, 1))  # [N, m, K]
    G /= h[:, None, None] ** hpow[None, :, None]
    G[:, :, 0] -= G.sum(axis=2)
    return G


@jax.jit
def vmap_weights(centres, nbr_points, w):
    """Naive JAX: the same system, solved by ``jax.vmap(jnp.linalg.solve)``."""
    dim = centres.shape[-1]
    W, cinv, h, hpow, w = _scaled_system(jnp, centres, nbr_points, w, dim)
    WB = W * w[..., None]
    A = jnp.einsum("nka,nkb->nab", WB, W * cinv)
    G = jax.vmap(jnp.linalg.solve)(A, jnp.swapaxes(WB, 1, 2))
    G = G / h[:, None, None] ** hpow[None, :, None]
    return G.at[:, :, 0].add(-jnp.sum(G, axis=2))


def blocks(n, rows):
    return [slice(s, min(s + rows, n)) for s in range(0, n, rows)]


def copy_bandwidth(nbytes, reps=7):
    """Bytes read + written per second by a large numpy copy into a preallocated array."""
    a = np.ones(nbytes // 8)
    b = np.empty_like(a)
    np.copyto(b, a)
    med, _ = timed(lambda: np.copyto(b, a), reps)
    return 2 * a.nbytes / med


# -- sections ------------------------------------------------------------------------------------


def bench_build(dim, n, p, idx, ref_kernel=None):
    names = mf.derivative_names(dim)
    k = K_OF[dim]
    res = {}
    kernels = [("build_weights", build_weights)]
    if ref_kernel is not None:
        kernels.append(("build_weights (ref kernel)", ref_kernel))
    w64 = None
    for label, kern in kernels:
        for dtype in (jnp.float64, jnp.float32):
            dn = jnp.dtype(dtype).name
            x = jnp.asarray(p, dtype)
            xn = jax.block_until_ready(x[jnp.asarray(idx)])
            w = unit_weights(idx.shape, jnp, dtype)
            t0 = time.perf_counter()
            comp = kern.lower(x, xn, w, names=names).compile()
            t_comp = time.perf_counter() - t0
            med, mn, reps, out = timed_auto(
                lambda comp=comp, x=x, xn=xn, w=w: jax.block_until_ready(comp(x, xn, w)), 8.0
            )
            res[label, dn] = med
            record("build", label, dim, n, dn, med, mn, reps, t_comp)
            if label == "build_weights" and dn == "float64":
                w64 = {r: np.asarray(out[0][r]) for r in names}
            del xn, w, out, comp

    # The memory floor of any kernel that returns fresh arrays: write the m [N, K] outputs
    # (reading w once); on this VM it is dominated by first-touch page faults.
    w = unit_weights(idx.shape, jnp)
    floor = jax.jit(lambda w: [w * (i + 1.0) for i in range(len(names))])
    med, mn, reps, _ = timed_auto(lambda w=w: jax.block_until_ready(floor(w)), 4.0, 3, 9)
    res["floor"] = med
    record(
        "build",
        f"floor: write {len(names)} fresh [N, K] arrays",
        dim,
        n,
        "float64",
        med,
        mn,
        reps,
        GBps=(len(names) + 1) * w.size * 8 / med / 1e9,
    )
    del w

    # Baselines, float64. They hold several [N, K, m] temporaries: on row blocks of 250k rows
    # where those would pass ~1e8 entries (3D at N = 1e6), and then said so.
    rows = n if n * k * len(names) <= 1e8 else 250_000
    note = f"row blocks of {rows}" if rows < n else ""
    pn, xnn, wn = p, p[idx], unit_weights(idx.shape)
    x, xn, w = jnp.asarray(pn), jnp.asarray(xnn), jnp.asarray(wn)
    t0 = time.perf_counter()
    comp = vmap_weights.lower(x[:rows], xn[:rows], w[:rows]).compile()
    t_comp = time.perf_counter() - t0

    def vmap_run(comp=comp, x=x, xn=xn, w=w):
        return [jax.block_until_ready(comp(x[s], xn[s], w[s])) for s in blocks(n, rows)]

    med, mn, reps, gv = timed_auto(vmap_run, 10.0, hi=5)
    res["vmap"] = med
    record(
        "build", "jax.vmap(jnp.linalg.solve)", dim, n, "float64", med, mn, reps, t_comp, note=note
    )
    gv = np.concatenate([np.asarray(g) for g in gv])
    del x, xn, w, comp

    def numpy_run():
        return [numpy_weights(pn[s], xnn[s], wn[s], dim) for s in blocks(n, rows)]

    med, mn, reps, g = timed_auto(numpy_run, 10.0, hi=5, warm=False)
    res["numpy"] = med
    record("build", "numpy batched solve", dim, n, "float64", med, mn, reps, note=note)
    g = np.concatenate(g)
    err = 0.0
    for i, r in enumerate(names):  # max |difference| / max |weight|, over derivatives
        scale = np.max(np.abs(g[:, i]))
        err = max(
            err,
            np.max(np.abs(w64[r] - g[:, i])) / scale,
            np.max(np.abs(gv[:, i] - g[:, i])) / scale,
        )
    t64, t32 = res["build_weights", "float64"], res["build_weights", "float32"]
    extra = {}
    if ref_kernel is not None:
        extra = dict(
            ref_over_new_f64=res["build_weights (ref kernel)", "float64"] / t64,
            ref_over_new_f32=res["build_weights (ref kernel)", "float32"] / t32,
        )
    record(
        "ratio",
        "numpy / build_weights",
        dim,
        n,
        numpy_over_f64=res["numpy"] / t64,
        f64_over_floor=t64 / res["floor"],
        numpy_over_f32=res["numpy"] / t32,
        vmap_over_f64=res["vmap"] / t64,
        max_rel_diff=float(err),
        **extra,
    )
    return res


def bench_apply(dim, n, p, idx, bw, reps=9):
    """One gather matvec and Operators.apply (all derivatives) against scipy CSR."""
    k = K_OF[dim]
    names = mf.derivative_names(dim)
    m, nnz = len(names), n * k
    x, nbr = jnp.asarray(p), jnp.asarray(idx)
    weights, h, pivot = build_weights(x, x[nbr], unit_weights(idx.shape, jnp), names=names)
    ops = Operators(nbr, jnp.ones(idx.shape, bool), weights, h, pivot, dim, "mfpm")
    u = jnp.asarray(np.sin(3 * p[:, 0]) + p[:, 1] ** 2)
    un = np.asarray(u)
    one = names[-1]  # a mixed second derivative
    w1 = weights[one]
    indptr = np.arange(0, nnz + 1, k)
    csr = lambda wr: sp.csr_matrix((np.asarray(wr).ravel(), idx.ravel(), indptr), shape=(n, n))
    res = {}

    gather = jax.jit(lambda w, nbr, u: jnp.sum(w * u[nbr], axis=1))
    t0 = time.perf_counter()
    gc = gather.lower(w1, nbr, u).compile()
    t_comp = time.perf_counter() - t0
    a1 = csr(w1)
    assert np.allclose(a1 @ un, np.asarray(gc(w1, nbr, u)), rtol=1e-9, atol=1e-6)
    med_g, mn_g, reps_g, _ = timed_auto(lambda: jax.block_until_ready(gc(w1, nbr, u)), 4.0, 5, 15)
    med_c, mn_c, reps_c, _ = timed_auto(lambda: a1 @ un, 4.0, 5, 15)
    b_one = nnz * (8 + 4) + 2 * n * 8  # weights, indices, u and result
    b_csr = b_one + (n + 1) * 4  # + indptr
    record(
        "apply",
        f"jax gather, 1 operator ({one})",
        dim,
        n,
        "float64",
        med_g,
        mn_g,
        reps_g,
        t_comp,
        GBps=b_one / med_g / 1e9,
        of_copy_bw=b_one / med_g / bw,
        csr_over_jax=med_c / med_g,
    )
    record(
        "apply",
        f"scipy CSR matvec, 1 operator ({one})",
        dim,
        n,
        "float64",
        med_c,
        mn_c,
        reps_c,
        GBps=b_csr / med_c / 1e9,
        of_copy_bw=b_csr / med_c / bw,
    )
    res["gather"], res["csr"] = med_g, med_c

    # Operators.apply: all derivatives in one call (one gather of u), against one stacked CSR
    med_a, mn_a, reps_a, _ = timed_auto(lambda: jax.block_until_ready(ops.apply(u)), 4.0, 5, 15)
    big = sp.vstack([csr(weights[r]) for r in names], format="csr")
    med_b, mn_b, reps_b, _ = timed_auto(lambda: big @ un, 4.0, 5, 15)
    b_all = m * nnz * 8 + nnz * 4 + (1 + m) * n * 8  # indices once
    b_big = m * nnz * 12 + (m * n + 1) * 4 + (1 + m) * n * 8
    record(
        "apply",
        f"Operators.apply ({m} operators)",
        dim,
        n,
        "float64",
        med_a,
        mn_a,
        reps_a,
        GBps=b_all / med_a / 1e9,
        of_copy_bw=b_all / med_a / bw,
        csr_over_jax=med_b / med_a,
    )
    record(
        "apply",
        f"scipy CSR [{m}N x N] matvec",
        dim,
        n,
        "float64",
        med_b,
        mn_b,
        reps_b,
        GBps=b_big / med_b / 1e9,
        of_copy_bw=b_big / med_b / bw,
    )

    w32, u32 = w1.astype(jnp.float32), u.astype(jnp.float32)
    gc32 = gather.lower(w32, nbr, u32).compile()
    med32, mn32, reps32, _ = timed_auto(
        lambda: jax.block_until_ready(gc32(w32, nbr, u32)), 4.0, 5, 15
    )
    b32 = nnz * (4 + 4) + 2 * n * 4
    record(
        "apply",
        f"jax gather, 1 operator ({one})",
        dim,
        n,
        "float32",
        med32,
        mn32,
        reps32,
        GBps=b32 / med32 / 1e9,
        of_copy_bw=b32 / med32 / bw,
    )
    res["apply"], res["csr_all"], res["gather32"] = med_a, med_b, med32
    res["gather_GBps"] = b_one / med_g / 1e9
    return res


def bench_order(dim, n):
    """Morton vs random order of the same points: KD-tree build + query, gather matvec."""
    k = K_OF[dim]
    p_rand = np.random.default_rng(1).uniform(size=(n, dim))
    p_mort = p_rand[mf.morton_order(p_rand)]
    gather = jax.jit(lambda w, nbr, u: jnp.sum(w * u[nbr], axis=1))
    res = {}
    for label, p in (("random", p_rand), ("morton", p_mort)):
        med_t, mn_t, reps_t, idx = timed_auto(lambda: knn_table(p, k), 20.0, 1, 5)
        nbr = jnp.asarray(idx)
        w = jnp.asarray(np.random.default_rng(2).normal(size=idx.shape))
        u = jnp.asarray(p[:, 0])
        med_g, mn_g, reps_g, _ = timed_auto(
            lambda: jax.block_until_ready(gather(w, nbr, u)), 4.0, 5, 15
        )
        record(
            "order", f"cKDTree build+query, {label} order", dim, n, "float64", med_t, mn_t, reps_t
        )
        record("order", f"jax gather matvec, {label} order", dim, n, "float64", med_g, mn_g, reps_g)
        res[label] = (med_t, med_g)
    record(
        "ratio",
        "random / morton order",
        dim,
        n,
        kdtree_random_over_morton=res["random"][0] / res["morton"][0],
        gather_random_over_morton=res["random"][1] / res["morton"][1],
    )
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="N = 1e4 only (smoke run, < 1 min)")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "operators.csv"))
    ap.add_argument(
        "--ref-kernel",
        default=None,
        metavar="PATH",
        help="also time build_weights from this copy of _operators.py",
    )
    args = ap.parse_args(argv)
    sizes = [10_000] if args.quick else [10_000, 100_000, 1_000_000]
    big = sizes[-1]
    ref = load_kernel(args.ref_kernel) if args.ref_kernel else None
    print(
        f"jax {jax.__version__} ({jax.default_backend()}), numpy {np.__version__}, "
        f"{os.cpu_count()} CPUs, {platform.machine()}, x64 on"
    )
    t_start = time.perf_counter()
    bw = copy_bandwidth(1 << (26 if args.quick else 30))
    record("memory", "numpy copy, read + write", 0, 0, GBps=bw / 1e9)
    summary, apply, order = {}, {}, {}
    for dim in (2, 3):
        k = K_OF[dim]
        for n in sizes:
            p = cloud(n, dim)
            med, mn, reps, idx = timed_auto(lambda: knn_table(p, k), 10.0, 3, 5)
            record("knn", "cKDTree build+query", dim, n, "int32", med, mn, reps)
            summary[dim, n] = bench_build(dim, n, p, idx, ref) | {"knn": med}
            if n == big:
                apply[dim] = bench_apply(dim, n, p, idx, bw)
            del idx
        order[dim] = bench_order(dim, big)

    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    keys = []
    for r in ROWS:
        keys += [k for k in r if k not in keys]
    with open(args.out, "w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=keys)
        wr.writeheader()
        wr.writerows(ROWS)
    print(
        f"\nwrote {args.out} ({time.perf_counter() - t_start:.0f} s); copy bandwidth "
        f"{bw / 1e9:.1f} GB/s\n"
    )
    ref_col = " ref kernel f64 [s] |" if ref else ""
    print(
        f"| dim | N | knn [s] | build f64 [s] | build f32 [s] |{ref_col} numpy [s] | "
        "vmap solve [s] | numpy / f64 | numpy / f32 | vmap / f64 | f64 [M particles/s] | "
        "write floor [s] |"
    )
    print("|---" * (12 + bool(ref)) + "|")
    for (dim, n), s in summary.items():
        t64, t32 = s["build_weights", "float64"], s["build_weights", "float32"]
        rc = f" {s['build_weights (ref kernel)', 'float64']:.3f} |" if ref else ""
        print(
            f"| {dim}D | {n:.0e} | {s['knn']:.3f} | {t64:.3f} | {t32:.3f} |{rc} "
            f"{s['numpy']:.3f} | {s['vmap']:.3f} | {s['numpy'] / t64:.1f}x | "
            f"{s['numpy'] / t32:.1f}x | {s['vmap'] / t64:.1f}x | {n / t64 / 1e6:.2f} | "
            f"{s['floor']:.3f} |"
        )
    for dim, a in apply.items():
        print(
            f"{dim}D N={big:.0e} apply: gather {a['gather'] * 1e3:.1f} ms "
            f"({a['gather_GBps']:.1f} GB/s = {a['gather_GBps'] * 1e9 / bw:.0%} of copy), CSR "
            f"{a['csr'] * 1e3:.1f} ms; Operators.apply {a['apply'] * 1e3:.1f} ms, stacked CSR "
            f"{a['csr_all'] * 1e3:.1f} ms; float32 gather {a['gather32'] * 1e3:.1f} ms"
        )
    for dim, o in order.items():
        print(
            f"{dim}D N={big:.0e} random / morton order: KD-tree "
            f"{o['random'][0]:.2f} / {o['morton'][0]:.2f} s = "
            f"{o['random'][0] / o['morton'][0]:.2f}x, gather {o['random'][1] * 1e3:.1f} / "
            f"{o['morton'][1] * 1e3:.1f} ms = {o['random'][1] / o['morton'][1]:.2f}x"
        )


if __name__ == "__main__":
    main()
