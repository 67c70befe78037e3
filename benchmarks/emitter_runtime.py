"""Warm run time of the main kernels under the current XLA_FLAGS (one setting per process).

Times, medians of 5 warm calls: the jitted operator weights of ``disc.with_points`` on the
Kirsch plate at order 2 (N ~ 4e4) and order 4 (N ~ 2e4), and the per-step time of a whole warm
``simulate`` on the 2D impulse bar (N ~ 3e3, t_end = 20). Run it once per setting, alternating,
to compare XLA's fusion emitters:

    python benchmarks/emitter_runtime.py
    XLA_FLAGS=--xla_cpu_use_fusion_emitters=false python benchmarks/emitter_runtime.py
"""

from __future__ import annotations

import os
import time

import jax
import numpy as np

import mfpm_jax as mf

jax.config.update("jax_enable_x64", True)


def median_time(f, repeats=5):
    f()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def main() -> None:
    out = {}
    for order, n in ((2, 40000), (4, 20000)):
        disc = mf.scenes.kirsch(n=n).discretize(order=order)
        pts = disc.points
        weights = jax.jit(lambda p, d=disc: d.with_points(p).d2)
        t = median_time(lambda: jax.block_until_ready(weights(pts)))
        out[f"weights order {order} N={disc.n}"] = t
    disc = mf.scenes.impulse_bar(n=3000).discretize()
    run = lambda: mf.simulate(disc, 20.0, save_every=10**6, observe=lambda t, u: u[0, 0])  # noqa: E731
    run()
    t0 = time.perf_counter()
    tr = run()
    out[f"bar simulate N={disc.n} {tr.n_steps} steps, per step"] = (
        time.perf_counter() - t0
    ) / tr.n_steps
    flags = os.environ.get("XLA_FLAGS", "default")
    for name, t in out.items():
        print(f"{flags:40s} {name:45s} {t * 1e3:9.3f} ms")


if __name__ == "__main__":
    main()
