"""Identify E and nu of the Kirsch plate from noisy displacements at 20 sensors (optax).

The data are the exact (Kirsch) displacements at 20 interior particles plus 1% Gaussian noise,
so the fit sees both noise and discretisation error (no inverse crime). The parameters are the
logs of E and nu relative to a start 50% off (E = 0.5e5, nu = 0.165).

    python examples/inverse_kirsch.py            # N = 4000, L-BFGS
    python examples/inverse_kirsch.py --n 800 --optimizer adam --steps 150
"""

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np
import optax

jax.config.update("jax_enable_x64", True)
import mfpm_jax as mf  # noqa: E402

TRUE = {"E": 1e5, "nu": 0.33}
START = {"E": 0.5e5, "nu": 0.165}


def run(n=4000, n_sensors=20, noise=0.01, optimizer="lbfgs", steps=20, seed=0):
    """Returns a dict with the recovered values, their relative errors and the loss history."""
    scene = mf.scenes.kirsch(n=n)
    disc = mf.discretize(scene.problem, k=21, weights="kernel")
    idx = mf.inverse.sensors(disc, n_sensors, seed=seed)
    data = mf.inverse.noisy(scene.exact_displacement(disc.points[idx]), noise, seed=seed)

    def material(theta):
        return mf.Material(
            E=START["E"] * jnp.exp(theta[0]), nu=START["nu"] * jnp.exp(theta[1]), plane="stress"
        )

    def loss(theta):
        sol = mf.solve_static(disc, material=material(theta))
        return mf.inverse.misfit(sol.displacement[idx], data)

    opt = optax.lbfgs() if optimizer == "lbfgs" else optax.adam(0.05)
    res = mf.inverse.fit(loss, jnp.zeros(2), opt, n_steps=steps)
    m = material(res.params)
    path = np.asarray(res.path)
    return {
        "n_particles": disc.n,
        "optimizer": optimizer,
        "iterations": res.n_steps,
        "E": float(m.E),
        "nu": float(m.nu),
        "E_error": float(m.E) / TRUE["E"] - 1,
        "nu_error": float(m.nu) / TRUE["nu"] - 1,
        "losses": res.losses.tolist(),
        "seconds": res.seconds,
        "E_path": (START["E"] * np.exp(path[:, 0])).tolist(),
        "nu_path": (START["nu"] * np.exp(path[:, 1])).tolist(),
        "sensors": idx.tolist(),
    }


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=4000)
    ap.add_argument("--optimizer", choices=["lbfgs", "adam"], default="lbfgs")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--noise", type=float, default=0.01)
    a = ap.parse_args()
    out = run(a.n, noise=a.noise, optimizer=a.optimizer, steps=a.steps)
    print(
        f"N = {out['n_particles']}, {out['optimizer']}, {out['iterations']} iterations, "
        f"{out['seconds']:.1f} s"
    )
    print(f"E  = {out['E']:.6g}  (error {100 * out['E_error']:+.2f}%)")
    print(f"nu = {out['nu']:.6g}  (error {100 * out['nu_error']:+.2f}%)")
    print(json.dumps({k: out[k] for k in ("E_error", "nu_error", "iterations", "seconds")}))
