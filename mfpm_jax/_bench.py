"""``mfpm-jax bench [--quick]``: the Kirsch plate at a few sizes, with a same-run baseline.

For each size: the SIF and displacement errors, the first solve (compile included) and the
median warm solve. The warm solve is set against a scipy SuperLU solve of a 2D five-point
Laplacian with the same number of unknowns, timed in the same run: absolute seconds on a shared
machine are noise, and the ratio says how the MFPM solve compares with a plain sparse direct
solve of that size on this machine today. The full studies are in ``benchmarks/``.
"""

from __future__ import annotations

import dataclasses
import statistics
import sys
import time

import numpy as np

QUICK_SIZES = (1000, 4000)
FULL_SIZES = (1000, 4000, 16000)
REPEATS = 3


def _laplacian_seconds(n_unknowns: int, repeats: int = REPEATS) -> float:
    """Median seconds of factor + solve for a five-point Laplacian of ~n_unknowns unknowns."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    m = max(2, int(round(np.sqrt(n_unknowns))))
    t = sp.diags([-1.0, 2.0, -1.0], [-1, 0, 1], shape=(m, m))
    eye = sp.identity(m)
    A = (sp.kron(t, eye) + sp.kron(eye, t)).tocsc()
    b = np.ones(A.shape[0])
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        spla.splu(A).solve(b)
        out.append(time.perf_counter() - t0)
    return statistics.median(out)


def _warm_seconds(disc, material, repeats: int = REPEATS) -> float:
    """Median seconds of a warm solve; each uses a new E so no cached factor is reused."""
    import jax

    from ._solve import solve_static

    out = []
    for i in range(repeats):
        mat = dataclasses.replace(material, E=material.E * (1 + (i + 2) * 1e-12))
        t0 = time.perf_counter()
        jax.block_until_ready(solve_static(disc, material=mat).displacement)
        out.append(time.perf_counter() - t0)
    return statistics.median(out)


def bench_rows(sizes) -> list[dict]:
    """One row per size: n, errors, first and warm solve seconds, baseline and ratio."""
    import jax

    from . import scenes
    from ._solve import solve_static

    rows = []
    for n in sizes:
        scene = scenes.kirsch(n=n)
        disc = scene.discretize()
        t0 = time.perf_counter()
        sol = solve_static(disc)
        jax.block_until_ready(sol.displacement)
        first = time.perf_counter() - t0
        errors = scene.errors(disc, sol).errors
        warm = _warm_seconds(disc, scene.problem.material)
        base = _laplacian_seconds(disc.n * disc.dim)
        rows.append(
            {
                "n": disc.n,
                "k": disc.k,
                "sif_error": errors["sif_error"],
                "displacement_l2": errors["displacement_l2"],
                "first_s": first,
                "warm_s": warm,
                "baseline_s": base,
                "ratio": warm / base,
            }
        )
    return rows


def format_rows(rows) -> str:
    head = (
        f"{'N':>7s} {'k':>3s} {'sif_error':>10s} {'disp_l2':>10s} {'first [s]':>10s} "
        f"{'warm [s]':>9s} {'scipy [s]':>10s} {'warm/scipy':>10s}"
    )
    lines = [
        "mfpm-jax bench: Kirsch plate (default layout, k, weights); warm = median of "
        f"{REPEATS} solves with new values; scipy = SuperLU of a 2D five-point Laplacian "
        "with as many unknowns, same run",
        head,
    ]
    for r in rows:
        lines.append(
            f"{r['n']:7d} {r['k']:3d} {r['sif_error']:10.3e} {r['displacement_l2']:10.3e} "
            f"{r['first_s']:10.2f} {r['warm_s']:9.3f} {r['baseline_s']:10.4f} "
            f"{r['ratio']:10.1f}"
        )
    return "\n".join(lines)


def run_bench(quick: bool = False) -> int:
    """Print the table; returns the exit code (0)."""
    import jax

    from ._cache import enable_compilation_cache

    enable_compilation_cache()
    jax.config.update("jax_enable_x64", True)
    rows = bench_rows(QUICK_SIZES if quick else FULL_SIZES)
    sys.stdout.write(format_rows(rows) + "\n")
    sys.stdout.flush()
    return 0
