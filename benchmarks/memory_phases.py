"""Peak and resident memory of each phase of a Lamé-sphere (or Kirsch) static solve (Linux only).

Each phase runs with the process's peak-RSS mark reset (``/proc/self/clear_refs``), so
"peak" is that phase's own high-water mark and "after" what stays resident when it ends:

    python benchmarks/memory_phases.py 100000          # N = 1e5 (about 3 minutes, 9 GB)
    python benchmarks/memory_phases.py 30000 --trim    # glibc malloc_trim(0) before the solve
    python benchmarks/memory_phases.py 100000 --factor-precision=float64  # float64 blocks
    python benchmarks/memory_phases.py 250000 --kirsch  # the Kirsch plate (order 4) instead

The phases are those of ``mf.solve_static`` on a concrete discretisation: ``discretize``,
the rigid-motion check, the right-hand side, the jitted system (CSR values and load), and the
host solve (factor + one solve).
"""

from __future__ import annotations

import gc
import sys
import time

import jax
import numpy as np

import mfpm_jax as mf
from mfpm_jax import _solve
from mfpm_jax._linsolve import _cache

jax.config.update("jax_enable_x64", True)


def _status():
    out = {}
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(("VmRSS", "VmHWM")):
                key, value = line.split(":")
                out[key] = int(value.split()[0]) / 1e6  # kB -> GB
    return out


def reset_peak():
    """Reset the process's peak-RSS mark (VmHWM) to its current RSS."""
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")


def phase(name, fn):
    reset_peak()
    t0 = time.perf_counter()
    result = fn()
    dt = time.perf_counter() - t0
    s = _status()
    print(f"{name:14s} {dt:7.1f} s   peak {s['VmHWM']:6.2f} GB   after {s['VmRSS']:6.2f} GB")
    return result


def main(n, trim=False, factor_precision="auto", name="lame_sphere"):
    scene = phase("scene", lambda: getattr(mf.scenes, name)(n=n))
    disc = phase("discretize", lambda: scene.discretize(factor_precision=factor_precision))
    st = disc.structure
    arrays = [getattr(st.pattern, k) for k in _solve._PATTERN_ARRAYS]
    sizes = [a.nbytes / 1e9 for a in arrays if a is not None]
    print(f"pattern: {st.pattern.nnz} nonzeros, index arrays {sum(sizes):.2f} GB")
    phase("rigid check", lambda: _solve.check_rigid_motions(disc))
    lam, mu = _solve._lame(disc.problem.material, disc.dim, disc.points.dtype)
    _, bcs, body = _solve.resolve(disc, None, None, None)
    f = phase("rhs", lambda: _solve.assemble_rhs(disc, bcs, body, 0.0))
    kernel = _solve._system_kernel(st)
    data, b = phase("system", lambda: jax.block_until_ready(kernel(disc.d2, disc.d1, lam, mu, f)))
    if trim:
        phase("malloc_trim", _cache._trim_heap)
    # as solve_static passes them: a concrete JAX array's view, kept by the factor as is
    solve = lambda: st.solver.solve(np.asarray(data), np.asarray(b), False, persistent=True)  # noqa: E731
    phase("host solve", solve)
    fac = st.solver.factor(np.asarray(data))  # the cached factor (equal values)
    print(f"factor ({type(fac).__name__}): {fac.nbytes / 1e9:.2f} GB counted")
    gc.collect()
    live = sum(a.nbytes for a in jax.live_arrays()) / 1e9
    print(f"live JAX arrays at the end: {live:.2f} GB")


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    precision = [a.split("=", 1)[1] for a in sys.argv if a.startswith("--factor-precision=")]
    main(
        int(float(args[0])) if args else 30000,
        trim="--trim" in sys.argv,
        factor_precision=(precision or ["auto"])[-1],
        name="kirsch" if "--kirsch" in sys.argv else "lame_sphere",
    )
