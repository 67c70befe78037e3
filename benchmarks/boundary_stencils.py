"""Interior-only boundary stencils against the default, on the dynamic scenes (issue 16).

For each scene and size, ``scene.run(boundary_stencils=...)`` with every other option at the
scene's default (its order, k, weights, damping, t_end): the scene's errors, the time step
(``0.9 * critical_dt``) and step count, whether K_BB is particle-local, the growth rate of the
scene's (damped) scheme (dense spectrum up to 1500 interior dofs, else simulate's pre-run
estimate), and
the warm time of the run (a second ``simulate`` on the same discretisation), per step.

    python benchmarks/boundary_stencils.py                       # -> results/boundary_stencils.csv
    python benchmarks/boundary_stencils.py --quick               # one small size per scene
    python benchmarks/boundary_stencils.py --user-clouds         # the default-stability clouds
    python benchmarks/boundary_stencils.py --only impulse_bar --sizes 400,800,1600 --t-end 1 \
        --out /tmp/bar_t1.csv                                    # before the reflection

``--user-clouds`` instead prints, for each user-built cloud of
``tests/test_default_stability.py`` (library defaults), the growth rate of the default damped
scheme and of the plain one (dense spectra) and the damped critical step, with either stencils.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import mfpm_jax as mf  # noqa: E402
from mfpm_jax._condense import blocks  # noqa: E402
from mfpm_jax._spectral import growth_estimate  # noqa: E402
from mfpm_jax._stabilize import resolve_stabilization  # noqa: E402
from mfpm_jax.scenes._base import simulate_scene  # noqa: E402

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
CASES = {
    "impulse_bar": (lambda n: mf.scenes.impulse_bar(n=n), (500, 1000, 2000, 4000, 8000)),
    "impulse_bar_jitter0.2": (
        lambda n: mf.scenes.impulse_bar(n=n, jitter=0.2),
        (500, 1000, 2000, 4000),
    ),
    "annulus": (lambda n: mf.scenes.annulus(n=n), (500, 1000, 2000, 4000, 8000)),
    "impulse_bar_3d": (lambda n: mf.scenes.impulse_bar_3d(n=n), (500, 1000, 2000, 4000)),
}


def row(name, make, n, bs, t_end=None):
    scene = make(n)
    rep = scene.run(boundary_stencils=bs, spectrum_max=1500, t_end=t_end)
    disc = rep.disc
    opts = scene.options(boundary_stencils=bs, t_end=t_end)
    t0 = time.perf_counter()
    traj, _ = simulate_scene(scene, disc, opts)
    jax.block_until_ready(traj.result)
    warm = time.perf_counter() - t0
    growth = rep.growth_rate
    if growth is None:
        mat = disc.problem.material
        res = resolve_stabilization(disc, mat, opts.get("stabilization"))
        est = growth_estimate(disc, mat, res)
        growth = None if est is None else est.growth_rate
    out = dict(
        scene=name,
        n=disc.n,
        t_end=rep.dt * rep.n_steps,
        boundary_stencils=bs,
        order=disc.order,
        k_bb_particle_local=blocks(disc.structure).block_local,
        K=disc.neighbours.shape[1],
        dt=rep.dt,
        n_steps=rep.n_steps,
        stable=rep.stable,
        growth_rate=growth,
        growth_from="dense" if rep.growth_rate is not None else "estimate",
        warm_s=round(warm, 4),
        warm_ms_per_step=round(1e3 * warm / max(rep.n_steps, 1), 4),
    )
    out.update({f"err_{k}": v for k, v in rep.errors.items()})
    return out


def user_clouds():
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
    from test_default_stability import CASES

    for name, make in CASES:
        for bs in ("all", "interior"):
            disc = mf.discretize(make(), boundary_stencils=bs)
            damped = mf.stability.spectrum(disc)
            plain = mf.stability.spectrum(disc, stabilization=None)
            print(
                f"{name:24s} {bs:8s} growth damped {damped.growth_rate:.3g} (dense "
                f"{damped.dense}), plain {plain.growth_rate:.3g}, critical_dt "
                f"{damped.critical_dt:.6g}",
                flush=True,
            )


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--user-clouds", action="store_true")
    ap.add_argument("--sizes", default="", help="comma-separated N (default: per scene)")
    ap.add_argument("--t-end", type=float, default=None, help="default: the scene's")
    ap.add_argument("--only", default="", help="comma-separated scene names")
    ap.add_argument("--out", default=os.path.join(RESULTS, "boundary_stencils.csv"))
    args = ap.parse_args()
    if args.user_clouds:
        return user_clouds()
    names = [s for s in args.only.split(",") if s] or list(CASES)
    rows = []
    for name in names:
        make, sizes = CASES[name]
        if args.sizes:
            sizes = [int(v) for v in args.sizes.split(",")]
        for n in sizes[:1] if args.quick else sizes:
            for bs in ("all", "interior"):
                r = row(name, make, n, bs, args.t_end)
                print(r, flush=True)
                rows.append(r)
    fields = list(dict.fromkeys(k for r in rows for k in r))
    with open(args.out, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
    for name in names:  # fitted rates of each error in N^(-1/dim)
        for bs in ("all", "interior"):
            sel = [r for r in rows if r["scene"] == name and r["boundary_stencils"] == bs]
            if len(sel) < 3:
                continue
            dim = 3 if name.endswith("3d") else 2
            x = np.log([r["n"] for r in sel]) / dim
            for key in [k for k in sel[0] if k.startswith("err_")]:
                y = np.log([float(r[key]) for r in sel])
                print(f"{name} {bs} {key}: rate {-np.polyfit(x, y, 1)[0]:.2f}")


if __name__ == "__main__":
    main()
