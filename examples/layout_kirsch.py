"""Optimise the positions of the particles near the hole of the Kirsch plate (topology fixed).

The interior particles within r < 2.5 a move by at most 0.3 h (a tanh bound keeps them inside
their cells, so neighbour tables, volumes and tags stay valid). The loss is the mean squared
stress error at the hole-edge particles, where the SIF lives; boundary particles stay on the
boundary. Reports SIF error, displacement_l2 and stress_l2 before and after, at fixed N.

    python examples/layout_kirsch.py            # N = 1000, 60 Adam steps
"""

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np
import optax

jax.config.update("jax_enable_x64", True)
import mfpm_jax as mf  # noqa: E402
from mfpm_jax.scenes.exact import KIRSCH, rel_l2  # noqa: E402


def run(n=1000, steps=60, lr=0.05, reach=2.5, bound=0.3):
    scene = mf.scenes.kirsch(n=n)
    disc = mf.discretize(scene.problem, k=21, weights="kernel")
    x0 = np.asarray(disc.points)
    a, s0 = KIRSCH["a"], KIRSCH["sigma0"]
    tags = np.asarray(scene.problem.cloud.tags)
    on_hole = (tags == 1).any(axis=1)
    near = np.linalg.norm(x0, axis=1) < reach * a
    free = np.flatnonzero(~scene.problem.cloud.is_boundary & near)
    hole = np.flatnonzero(on_hole)
    edge = x0[hole][np.argsort(np.arctan2(x0[hole, 1], x0[hole, 0]))]
    h = float(np.median(np.linalg.norm(np.diff(edge, axis=0), axis=1)))
    exact_edge = jnp.asarray(scene.exact_stress(x0[hole]))

    def positions(d):
        return jnp.asarray(x0).at[free].add(bound * h * jnp.tanh(d))

    def loss(d):
        s = mf.solve_static(disc.with_points(positions(d))).stress
        return jnp.mean((s[hole] - exact_edge) ** 2) / s0**2

    def errors(d):
        x = positions(d)
        sol = mf.solve_static(disc.with_points(x))
        sif = float(jnp.max(sol.stress[:, 0, 0])) / s0
        return {
            "sif_error": abs(sif - 3.0) / 3.0,
            "displacement_l2": rel_l2(sol.displacement, scene.exact_displacement(x)),
            "stress_l2": rel_l2(sol.stress, scene.exact_stress(x)),
        }

    d0 = jnp.zeros((len(free), 2))
    before = errors(d0)
    res = mf.inverse.fit(loss, d0, optax.adam(lr), n_steps=steps)
    after = errors(res.params)
    moved = np.asarray(positions(res.params))
    return {
        "n_particles": disc.n,
        "n_moved": len(free),
        "h": h,
        "before": before,
        "after": after,
        "losses": res.losses.tolist(),
        "seconds": res.seconds,
        "points_before": x0.tolist(),
        "points_after": moved.tolist(),
        "moved": free.tolist(),
    }


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=60)
    a = ap.parse_args()
    out = run(a.n, a.steps)
    print(
        f"N = {out['n_particles']}, {out['n_moved']} particles moved, {a.steps} Adam steps, "
        f"{out['seconds']:.1f} s"
    )
    for key in ("sif_error", "displacement_l2", "stress_l2"):
        print(f"{key:16s} before {out['before'][key]:.3e}  after {out['after'][key]:.3e}")
    print(json.dumps({"before": out["before"], "after": out["after"]}))
