"""Identify E (the wave speed) and the load amplitude sigma0 of the impulse bar from a
displacement record at one sensor (x = L/2), with optax.

The record is the exact series u_x(L/2, t) for t in [0, 2] (the pulse passes, reflects at the
clamp and comes back) plus 1% noise. The start is 20% off in E and in sigma0. The time step is
half the critical step of the starting model, so that the fit can raise E by up to ~3x
without crossing the stability limit.

    python examples/inverse_bar.py              # n = 400 particles, L-BFGS
"""

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np
import optax

jax.config.update("jax_enable_x64", True)
import mfpm_jax as mf  # noqa: E402
from mfpm_jax.scenes.exact import BAR, bar_load  # noqa: E402


def run(n=400, t_end=2.0, noise=0.01, steps=12, start=(0.8, 1.2), seed=1):
    scene = mf.scenes.impulse_bar(n=n)
    disc = mf.discretize(scene.problem, k=9)
    s = int(mf.inverse.nearest(disc, [[0.5 * BAR["L"], 0.5 * BAR["H"]]])[0])
    dt = 0.5 * mf.critical_dt(disc)
    n_steps = int(np.ceil(t_end / dt))
    save = max(1, n_steps // 100)
    E0, s00 = start[0] * BAR["E"], start[1] * BAR["sigma0"]

    def record(theta, T=t_end):
        E, s0 = E0 * jnp.exp(theta[0]), s00 * jnp.exp(theta[1])

        def load(x, t):
            e0 = jnp.asarray([1.0, 0.0], x.dtype)
            return jnp.broadcast_to(e0 * bar_load(t, s0, BAR["b"], BAR["t0"]), x.shape)

        bcs = {1: mf.Displacement(0.0), 2: mf.Traction(0.0), 3: mf.Traction(load)}
        mat = mf.Material(E=E, nu=0.0, rho=BAR["rho"], plane="strain")
        tr = mf.simulate(
            disc, T, dt=dt, save_every=save, material=mat, bcs=bcs, observe=lambda t, u: u[s, 0]
        )
        return tr.times, tr.observed

    times, _ = record(jnp.zeros(2))  # the sample times (and a compile of the forward run)
    exact = jnp.stack([scene.exact_displacement(disc.points[s : s + 1], t)[0, 0] for t in times])
    data = mf.inverse.noisy(exact, noise, seed=seed)
    loss = lambda theta: mf.inverse.misfit(record(theta)[1], data)
    res = mf.inverse.fit(loss, jnp.zeros(2), optax.lbfgs(), n_steps=steps)
    E, s0 = E0 * float(jnp.exp(res.params[0])), s00 * float(jnp.exp(res.params[1]))
    return {
        "n_particles": disc.n,
        "n_steps": n_steps,
        "sensor": s,
        "iterations": res.n_steps,
        "E": E,
        "sigma0": s0,
        "E_error": E / BAR["E"] - 1,
        "sigma0_error": s0 / BAR["sigma0"] - 1,
        "losses": res.losses.tolist(),
        "seconds": res.seconds,
        "times": np.asarray(times).tolist(),
        "data": np.asarray(data).tolist(),
        "fit": np.asarray(record(res.params)[1]).tolist(),
    }


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=400)
    ap.add_argument("--steps", type=int, default=12)
    a = ap.parse_args()
    out = run(a.n, steps=a.steps)
    print(
        f"N = {out['n_particles']}, {out['n_steps']} time steps, {out['iterations']} L-BFGS "
        f"iterations, {out['seconds']:.1f} s"
    )
    print(f"E      = {out['E']:.6g}  (error {100 * out['E_error']:+.2f}%)")
    print(f"sigma0 = {out['sigma0']:.6g}  (error {100 * out['sigma0_error']:+.2f}%)")
    print(json.dumps({k: out[k] for k in ("E_error", "sigma0_error", "iterations", "seconds")}))
