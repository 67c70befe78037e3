"""Sharded dynamics benchmark: per-step halo traffic, collectives and time on 1, 2, 4 devices.

The 2D impulse bar (traction boundaries: K_BB general, recovered through an all-gather of r_B)
and its displacement-only variant (K_BB block-local), k = 9, on forced CPU host devices in one
process (``XLA_FLAGS=--xla_force_host_platform_device_count=4``, set below before JAX starts).
For each device count P, undamped and with the default Caughey damping:

1. halo bytes per device and per exchange (exact distinct values and the padded tables sent),
   exchanges and collectives per step counted in the compiled HLO of the inner step loop;
2. time per step: the jitted chunk (``mfpm_jax._shard_run.compiled_chunk``) with ``save_every``
   = n_steps, one saved frame, median of 3 warm calls divided by the steps; the single-device
   ``mf.simulate`` per step is timed in the same run (marginal cost between two step counts);
3. bytes a device moves per step through collectives against the copy bandwidth of a large
   numpy array measured in the same run (an all-gather is counted at its full output size).

Forced host devices share the machine's cores, so time per step does not fall with P here:
the rows show the overhead of the exchange, not a speed-up (no GPU or second host was
available).

    python benchmarks/sharding.py             # N = 2e4 -> results/sharding.csv
    python benchmarks/sharding.py --n 100000
    python benchmarks/sharding.py --quick     # N = 2e3, a smoke run
    python benchmarks/sharding.py --n 100000 --bc traction --boundary-solver gmres \\
        --out benchmarks/results/sharding_gmres.csv  # K_BB by GMRES on every shard
"""

from __future__ import annotations

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=4")

import argparse  # noqa: E402
import csv  # noqa: E402
import re  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import Mesh  # noqa: E402

import mfpm_jax as mf  # noqa: E402
from mfpm_jax._shard_run import compiled_chunk, shard_boundary_method  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")
FIELDS = [
    "bc",
    "damping",
    "boundary_solver",
    "n",
    "P",
    "own_interior_max",
    "halo_exact_B_max",
    "halo_padded_B",
    "exchanges_step",
    "ppermute_step",
    "allgather_step",
    "allgather_B",
    "bytes_step",
    "t_step_ms",
    "t_single_ms",
    "ratio_single",
    "copy_bw_GBs",
    "t_copy_ms",
    "load",
]
_COLL = re.compile(
    r"= (\w+)\[([0-9,]*)\][^=]* (all-gather|collective-permute|all-reduce)"
    r"(-start)?\("
)
_ITEM = {"f64": 8, "f32": 4, "s32": 4, "pred": 1}


def med(f, reps=3):
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(f())
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def copy_bandwidth():
    a = np.ones(25_000_000)
    b = np.empty_like(a)
    t = med(lambda: np.copyto(b, a), 5)
    return 2 * a.nbytes / t  # read + write


def step_collectives(hlo):
    """Collectives in the body of the step loop (a chunk of one saved group has one loop;
    the saved frame's boundary recovery sits outside it)."""
    comps, name = {}, None
    for line in hlo.splitlines():
        head = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
        if head:
            name = head.group(1)
            comps[name] = []
        elif name is not None:
            comps[name].append(line)
    bodies = {
        m.group(1)
        for lines in comps.values()
        for line in lines
        for m in [re.search(r"body=%?([\w.\-]+)", line)]
        if m and " while(" in line
    }
    out = {"collective-permute": [0, 0], "all-gather": [0, 0], "all-reduce": [0, 0]}
    for body in bodies:
        for line in comps.get(body, []):
            m = _COLL.search(line)
            if m:
                n = int(np.prod([int(v) for v in m.group(2).split(",") if v]))
                out[m.group(3)][0] += 1
                out[m.group(3)][1] += n * _ITEM[m.group(1)]
    return out


def bar(n, bc):
    p = mf.scenes.impulse_bar(n=n).problem
    if bc == "displacement":
        pull = lambda x, t: jnp.zeros_like(x).at[:, 0].set(0.01 * jnp.sin(4.0 * t))
        bcs = {1: mf.Displacement(0.0), 2: mf.Displacement(0.0), 3: mf.Displacement(pull)}
        p = mf.Problem(p.cloud, p.material, bcs)
    return mf.discretize(p, k=9, weights="kernel")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=20000)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=os.path.join(RESULTS, "sharding.csv"))
    ap.add_argument(
        "--boundary-solver",
        default="auto",
        choices=("auto", "dense", "gmres"),
        help="K_BB recovery of the traction rows, sharded and single-device (default auto)",
    )
    ap.add_argument("--bc", default="traction,displacement", help="comma-separated variants")
    a = ap.parse_args()
    bs = a.boundary_solver
    n, steps = (2000, 50) if a.quick else (a.n, a.steps)
    bw = copy_bandwidth()
    rows = []
    for bc in a.bc.split(","):
        disc = bar(n, bc)
        for damping in (None, "caughey"):
            dt = 0.9 * mf.critical_dt(disc, stabilization=damping)
            one = lambda k: mf.simulate(
                disc, k * dt, dt=dt, save_every=k, stabilization=damping, boundary_solver=bs
            )
            for k in (steps // 2, steps):
                one(k)  # compile
            t_single = (
                med(lambda: one(steps).displacement) - med(lambda: one(steps // 2).displacement)
            ) / (steps - steps // 2)
            for P in (1, 2, 4):
                sh = mf.shard(disc, Mesh(np.array(jax.devices()[:P]), ("p",)))
                hb = sh.halo_bytes()
                comp, args = compiled_chunk(
                    sh, dt, damping, save_every=steps, m=1, boundary_solver=bs
                )
                coll = step_collectives(comp.as_text())
                t = med(lambda: comp(*args)) / steps
                moved = coll["collective-permute"][1] + coll["all-gather"][1]
                row = {
                    "bc": bc,
                    "damping": str(damping),
                    "boundary_solver": shard_boundary_method(sh, bs),
                    "n": disc.n,
                    "P": P,
                    "own_interior_max": sh.nI,
                    "halo_exact_B_max": max(hb["exact_per_shard"]),
                    "halo_padded_B": hb["padded_per_shard"],
                    "exchanges_step": 2 if damping is None else 5,  # _shard_step.py
                    "ppermute_step": coll["collective-permute"][0],
                    "allgather_step": coll["all-gather"][0],
                    "allgather_B": coll["all-gather"][1],
                    "bytes_step": moved,
                    "t_step_ms": 1e3 * t,
                    "t_single_ms": 1e3 * t_single,
                    "ratio_single": t / t_single,
                    "copy_bw_GBs": bw / 1e9,
                    "t_copy_ms": 1e3 * moved / bw,
                    "load": os.getloadavg()[0],
                }
                rows.append(row)
                print(
                    {k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()},
                    flush=True,
                )
    os.makedirs(os.path.dirname(a.out), exist_ok=True)
    with open(a.out, "w", newline="") as f:
        w = csv.DictWriter(f, FIELDS)
        w.writeheader()
        w.writerows(rows)


if __name__ == "__main__":
    main()
