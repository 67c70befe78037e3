"""Small helpers for inverse problems: sensors, noisy data, and an optax fitting loop.

The optimiser stays the caller's choice, as optax users expect: :func:`fit` takes any
``optax.GradientTransformation`` and a loss ``f(params) -> scalar`` written with
:func:`mfpm_jax.solve_static` or :func:`mfpm_jax.simulate`, which are differentiable end to end.

Example (identify E and nu of the Kirsch plate from 20 noisy sensors)::

    import optax
    scene = mf.scenes.kirsch(n=2000)
    disc = mf.discretize(scene.problem, k=21, weights="kernel")
    idx = mf.inverse.sensors(disc, 20)
    data = mf.inverse.noisy(scene.exact_displacement(disc.points[idx]), 0.01, seed=0)

    def loss(theta):  # theta = log of (E, nu) relative to the starting guess
        E, nu = 0.5e5 * jnp.exp(theta[0]), 0.165 * jnp.exp(theta[1])
        u = mf.solve_static(disc, material=mf.Material(E=E, nu=nu, plane="stress"))
        return mf.inverse.misfit(u.displacement[idx], data)

    result = mf.inverse.fit(loss, jnp.zeros(2), optax.adam(0.05), n_steps=300)
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

__all__ = ["FitResult", "fit", "sensors", "nearest", "noisy", "misfit"]


def sensors(disc, n: int, *, interior: bool = True, seed: int = 0) -> np.ndarray:
    """``[n]`` particle indices spread over the domain (greedy farthest-point sampling).

    Args:
        disc: a discretisation (or anything with ``.points`` and, if ``interior``, ``.plan``).
        n: number of sensors, ``1 <= n <= N``.
        interior: only pick interior particles (those carrying the Navier rows).
        seed: chooses the first sensor.
    """
    x = np.asarray(disc.points, np.float64)
    pool = np.asarray(disc.plan.interior) if interior else np.arange(len(x))
    if isinstance(n, bool) or int(n) != n:
        raise ValueError(f"sensors: `n` = {n!r}; use an int (the number of sensors).")
    n = int(n)
    if not 1 <= n <= len(pool):
        raise ValueError(f"sensors: `n` = {n}; use 1 <= n <= {len(pool)} (candidate particles).")
    rng = np.random.default_rng(seed)
    chosen = [int(rng.integers(len(pool)))]
    d = np.linalg.norm(x[pool] - x[pool[chosen[0]]], axis=1)
    for _ in range(n - 1):
        j = int(np.argmax(d))
        chosen.append(j)
        d = np.minimum(d, np.linalg.norm(x[pool] - x[pool[j]], axis=1))
    return pool[np.asarray(chosen)]


def nearest(disc, where) -> np.ndarray:
    """Indices of the particles nearest to the ``[m, dim]`` locations ``where``."""
    _, idx = cKDTree(np.asarray(disc.points)).query(np.atleast_2d(np.asarray(where, float)))
    return np.asarray(idx)


def noisy(values, level: float, *, seed: int = 0):
    """``values`` plus Gaussian noise of standard deviation ``level`` times their RMS."""
    if not level >= 0:
        raise ValueError(f"noisy: `level` = {level}; use a relative noise level >= 0.")
    v = np.asarray(values, np.float64)
    rms = np.sqrt(np.mean(v**2))
    return jnp.asarray(v + level * rms * np.random.default_rng(seed).standard_normal(v.shape))


def misfit(predicted, observed):
    """Relative least-squares misfit ``||predicted - observed||^2 / ||observed||^2``."""
    observed = jnp.asarray(observed)
    return jnp.sum((predicted - observed) ** 2) / jnp.sum(observed**2)


@dataclasses.dataclass(frozen=True)
class FitResult:
    """Result of :func:`fit`.

    Attributes:
        params: the final parameters (same pytree as the start).
        losses: ``[n]`` loss at every iteration (before its update).
        path: the parameters at every iteration, stacked along a leading axis.
        n_steps: iterations run; converged: whether ``tol`` stopped the loop.
        seconds: wall time of the loop (the first iteration includes the compile).
    """

    params: object
    losses: np.ndarray
    path: object
    n_steps: int
    converged: bool
    seconds: float


def fit(
    loss: Callable,
    params,
    optimizer,
    n_steps: int = 200,
    *,
    tol: float | None = None,
    jit: bool = True,
    callback: Callable | None = None,
) -> FitResult:
    """Minimise ``loss(params)`` with an optax optimiser.

    Args:
        loss: ``f(params) -> scalar``; differentiable (jit-able if ``jit``).
        params: the starting pytree.
        optimizer: an ``optax.GradientTransformation`` (e.g. ``optax.adam(0.05)``).
        n_steps: the most iterations.
        tol: stop once the loss is below ``tol``.
        jit: jit ``value_and_grad(loss)`` (one compile for the whole loop).
        callback: optional ``f(i, params, loss)`` called on the host every iteration.

    Returns:
        :class:`FitResult`. A non-finite loss or gradient stops the loop with ``FloatingPointError``
        naming the iteration; the path so far is attached as ``err.result``.
    """
    import optax

    if isinstance(n_steps, bool) or int(n_steps) != n_steps or n_steps < 1:
        raise ValueError(f"fit: `n_steps` = {n_steps!r}; use an int >= 1 (iterations).")
    if not (hasattr(optimizer, "init") and hasattr(optimizer, "update")):
        raise ValueError(
            f"fit: `optimizer` is {type(optimizer).__name__}; pass an optax "
            "GradientTransformation, e.g. optax.adam(0.05) or optax.lbfgs()."
        )
    vg = jax.value_and_grad(loss)
    if jit:
        vg = jax.jit(vg)

    # Extra arguments let line-search optimisers (optax.lbfgs) evaluate the loss; the others
    # ignore them.
    optimizer = optax.with_extra_args_support(optimizer)

    @jax.jit
    def update(p, state, g, value):
        upd, state = optimizer.update(g, state, p, value=value, grad=g, value_fn=loss)
        return optax.apply_updates(p, upd), state

    state = optimizer.init(params)
    losses, path, converged = [], [], False
    t0 = time.perf_counter()
    for i in range(int(n_steps)):
        value_arr, grad = vg(params)
        value = float(value_arr)
        losses.append(value)
        path.append(params)
        if callback is not None:
            callback(i, params, value)
        finite = np.isfinite(value) and all(
            bool(jnp.all(jnp.isfinite(g))) for g in jax.tree_util.tree_leaves(grad)
        )
        if not finite:
            err = FloatingPointError(
                f"fit: the loss or its gradient is not finite at iteration {i} (loss {value}); "
                f"lower the learning rate or bound the parameters."
            )
            err.result = _result(params, losses, path, i, False, t0)
            raise err
        if tol is not None and value < tol:
            converged = True
            break
        params, state = update(params, state, grad, value_arr)
    return _result(params, losses, path, len(losses), converged, t0)


def _result(params, losses, path, n, converged, t0):
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *path)
    return FitResult(params, np.asarray(losses), stacked, n, converged, time.perf_counter() - t0)
