"""Eager ``jax.grad`` through ``simulate`` (no jit around the loss), three calls in a row.

An inverse loop written without ``jax.jit`` pays the compile of every call; with the step
kernels jitted under an eager grad, a repeated call with the same loads compiles nothing.
Prints each call's backend compile count and wall time (benchmarks/README.md, "Gradients").

    python benchmarks/eager_grad.py
"""

import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.monitoring as monitoring  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import mfpm_jax as mf  # noqa: E402


def main():
    compiles = [0]

    def listen(event, duration, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles[0] += 1

    monitoring.register_event_duration_secs_listener(listen)
    disc = mf.scenes.impulse_bar(n=150).discretize(k=9)
    dt = 0.5 * mf.critical_dt(disc)

    def loss(E):
        mat = mf.Material(E=E, nu=0.0, rho=100.0)
        tr = mf.simulate(disc, 0.4, dt=dt, save_every=5, material=mat)
        return jnp.sum(tr.displacement[-1] ** 2)

    for E in (100.0, 101.0, 102.0):
        compiles[0] = 0
        t = time.perf_counter()
        g = jax.grad(loss)(E)
        print(
            f"E = {E}: grad {float(g):.10e}, {compiles[0]} compiles, "
            f"{time.perf_counter() - t:.2f} s",
            flush=True,
        )


if __name__ == "__main__":
    main()
