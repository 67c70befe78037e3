"""The impulse bar on several devices and processes with ``mf.simulate_sharded``.

One process with forced CPU devices (JAX reads XLA_FLAGS at start-up, before the first import):

    XLA_FLAGS=--xla_force_host_platform_device_count=4 python examples/distributed_bar.py

Two processes on this machine, two CPU devices each (this script starts both, waits for
them and stops; gloo CPU collectives, coordinator on 127.0.0.1):

    python examples/distributed_bar.py --local-processes 2

On a cluster, start one process per host or per GPU with the same arguments and let
``jax.distributed.initialize()`` read the coordinator and process ids from the scheduler
(SLURM, Open MPI, Kubernetes), or pass them:

    python examples/distributed_bar.py --coordinator HOST0:12345 --processes 8 --process-id $RANK

Every process builds the same discretisation and partition (deterministic host code), runs
its own devices' blocks, and receives the frames in particle order.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time


def run(args):
    import jax

    jax.config.update("jax_enable_x64", True)
    if args.processes > 1:
        # CPU devices need a collectives backend across processes (GPUs use NCCL); asking
        # for the backend here would start XLA before initialize, which is an error
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(
            coordinator_address=args.coordinator,
            num_processes=args.processes,
            process_id=args.process_id,
            initialization_timeout=120,
        )
    import numpy as np
    from jax.sharding import Mesh

    import mfpm_jax as mf

    scene = mf.scenes.impulse_bar(n=args.n)
    disc = mf.discretize(scene.problem, k=9, weights="kernel")
    mesh = Mesh(np.array(jax.devices()), ("particles",))
    sharded = mf.shard(disc, mesh)
    t0 = time.perf_counter()
    traj = mf.simulate_sharded(sharded, args.t_end, save_every=50)
    wall = time.perf_counter() - t0
    x = np.asarray(disc.points)
    tip = np.argmax(x[:, 0] - np.abs(x[:, 1] - 0.1))  # the particle at the loaded end's middle
    if jax.process_index() == 0:
        print(
            f"{jax.process_count()} process(es), {len(jax.devices())} devices, "
            f"{disc.n} particles, interior per shard {sharded.n_interior.tolist()}, "
            f"halo per shard {(sharded.halo_I + sharded.halo_B).tolist()}"
        )
        print(
            f"{traj.n_steps} steps in {wall:.1f} s (compile included); tip displacement "
            f"at t = {float(traj.times[-1]):.2f}: {float(traj.displacement[-1][tip, 0]):.4e}"
        )
    if args.processes > 1:
        jax.distributed.shutdown()


def launch_local(args):
    """Start ``--local-processes`` copies of this script on 127.0.0.1 and wait for them."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    n = args.local_processes
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={args.devices}")
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                __file__,
                "--n",
                str(args.n),
                "--t-end",
                str(args.t_end),
                "--coordinator",
                f"127.0.0.1:{port}",
                "--processes",
                str(n),
                "--process-id",
                str(i),
            ],
            env=env,
        )
        for i in range(n)
    ]
    rc = 0
    for p in procs:
        try:
            rc = rc or p.wait(timeout=args.timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            rc = 1
    sys.exit(rc)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000, help="target particle count")
    ap.add_argument("--t-end", type=float, default=1.0)
    ap.add_argument("--coordinator", default="127.0.0.1:12345")
    ap.add_argument("--processes", type=int, default=1)
    ap.add_argument("--process-id", type=int, default=0)
    ap.add_argument(
        "--local-processes",
        type=int,
        default=0,
        help="start this many processes on localhost and wait for them",
    )
    ap.add_argument("--devices", type=int, default=2, help="CPU devices per local process")
    ap.add_argument("--timeout", type=float, default=600.0)
    a = ap.parse_args()
    launch_local(a) if a.local_processes else run(a)
