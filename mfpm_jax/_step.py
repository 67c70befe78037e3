"""The pure leapfrog step ``State -> State`` of the condensed system (paper eqs. 12-17).

    rho (s_I^{n+1} - 2 s_I^n + s_I^{n-1}) / dt^2 = K_II s_I^n + K_IB s_B^n + b_I(t_n),
    s_B^n = K_BB^{-1} (g(t_n) - K_BI s_I^n)

Everything here is a function of arrays: the :class:`~mfpm_jax._prepare.Prepared` operator
data, the load values and the :class:`State`. Nothing is read from a discretisation, so the
step jits, vmaps and differentiates, and a sharded driver can call it on its own arrays.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._condense import condensed_apply
from ._solve import body_force_at, boundary_rhs

__all__ = ["State", "Loads", "step", "start", "record", "boundary_values"]


class State(NamedTuple):
    """The leapfrog state after ``step`` steps (nI interior dofs, nB boundary dofs)."""

    s_prev: jax.Array  # [nI] interior displacement at step n - 1
    s_cur: jax.Array  # [nI] interior displacement at step n
    sB_prev: jax.Array  # [nB] boundary displacement at step n - 1 (damped schemes), else [0]
    step: jax.Array  # [] int32: n
    status: jax.Array  # [] int32: 0 ok, 1 non-finite state, 2 growth past the bound
    failed: jax.Array  # [] int32: first failing step, -1 if none


class Loads(NamedTuple):
    """Per-call load data: ``bcs`` (dict tag -> condition) and ``body_force`` (None or f)."""

    bcs: dict
    body_force: object


class _View(NamedTuple):
    # the three attributes boundary_rhs / body_force_at read from a discretisation
    plan: object
    points: jax.Array
    dim: int


def _g_boundary(prep, loads, t):
    """``[nB]`` boundary-row right-hand side g(t), in the order of ``blocks().B``."""
    lay = prep.static.layout
    gT, gV = boundary_rhs(_View(lay.plan, prep.points, lay.dim), loads.bcs, t)
    g = jnp.zeros((lay.nB,), prep.points.dtype)
    return g.at[lay.loc_t].set(gT).at[lay.loc_v].set(gV)


def _body(prep, loads, t):
    lay = prep.static.layout
    return body_force_at(_View(lay.plan, prep.points, lay.dim), loads.body_force, t).reshape(-1)


def full_field(prep, s_I, s_B):
    """``[N, dim]`` displacement from interior and boundary dofs (the cloud's order)."""
    lay, ix = prep.static.layout, prep.index
    u = jnp.zeros((lay.n * lay.dim,), s_I.dtype).at[ix["I"]].set(s_I).at[ix["B"]].set(s_B)
    return u.reshape(lay.n, lay.dim)


def _operator(prep):
    return condensed_apply(prep.static.layout.structure, prep.ops, prep.static.boundary_solver)


def boundary_values(prep, loads, s_I, t):
    """``[nB]`` boundary dofs that satisfy the boundary rows at time t."""
    boundary, _ = _operator(prep)
    return boundary(s_I, _g_boundary(prep, loads, t))


def _accel(prep, loads, s_I, t):
    boundary, force = _operator(prep)
    s_B = boundary(s_I, _g_boundary(prep, loads, t))
    return (force(s_I, s_B) + _body(prep, loads, t)) / prep.rho, s_B


def _hyperviscous(prep, v):
    # (-1)^(p+1) gamma h^(2p) Delta_h^p v with the MFPM Laplacian weights (_stabilize.py)
    w, scale = prep.hv
    nbr = prep.index["nbr"]
    out = v
    for _ in range(prep.static.p):
        out = jnp.einsum("nk,nkc->nc", w, out[nbr])
    return scale.astype(v.dtype)[:, None] * out


def _accel_damped(prep, loads, s_cur, s_prev, sB_prev, t):
    # The damping acts on the half-step velocity v^{n-1/2} (boundary values included), so the
    # step stays explicit. Caughey C = beta (-A)^p (Rayleigh: p = 1): w = (-A)^(p-1) v, the
    # first A with v's true boundary values, later ones with homogeneous boundary data; then
    # A s - C v = A (s + beta w) shares the step's force evaluation.
    st, dt = prep.static, prep.static.dt
    boundary, force = _operator(prep)
    # the previous step's boundary values start an iterative K_BB solve
    s_B = boundary(s_cur, _g_boundary(prep, loads, t), sB_prev)
    v_I, v_B = (s_cur - s_prev) / dt, (s_B - sB_prev) / dt
    f = _body(prep, loads, t)
    if st.kind in ("rayleigh", "caughey"):
        w_I, w_B = v_I, v_B
        for _ in range(st.p - 1):
            w_I = -force(w_I, w_B) / prep.rho
            w_B = boundary(w_I, jnp.zeros_like(w_B))
        return (force(s_cur + prep.beta * w_I, s_B + prep.beta * w_B) + f) / prep.rho, s_B
    a = (force(s_cur, s_B) + f) / prep.rho
    return a + _hyperviscous(prep, full_field(prep, v_I, v_B)).reshape(-1)[prep.index["I"]], s_B


def step(prep, loads, state: State) -> State:
    """One leapfrog step. The blow-up check is one local reduction (``max |s|``, which is NaN
    or inf exactly when the state is not finite); after a failure the state is NaN."""
    dt = prep.static.dt
    t = state.step * dt
    if prep.static.kind == "none":
        a, sB_cur = _accel(prep, loads, state.s_cur, t)
        sB_cur = state.sB_prev
    else:
        a, sB_cur = _accel_damped(prep, loads, state.s_cur, state.s_prev, state.sB_prev, t)
    s_next = 2 * state.s_cur - state.s_prev + dt * dt * a
    peak = jnp.max(jnp.abs(s_next))
    new = jnp.where(jnp.isfinite(peak), jnp.where(peak > prep.bound, 2, 0), 1)
    fail_now = (state.status == 0) & (new > 0)
    status = jnp.where(state.status == 0, new, state.status).astype(jnp.int32)
    failed = jnp.where(fail_now, state.step + 1, state.failed).astype(jnp.int32)
    s_next = jnp.where(status > 0, jnp.nan, s_next)
    return State(state.s_cur, s_next, sB_cur, state.step + 1, status, failed)


def start(prep, loads, U0, V0) -> State:
    """The state at step 0: ``s^{-1}`` from a Taylor step, so the scheme is second order with
    the initial velocity (redone once with the damped acceleration for damped schemes)."""
    dt = prep.static.dt
    a0, _ = _accel(prep, loads, U0, 0.0)
    s_prev = U0 - dt * V0 + 0.5 * dt * dt * a0
    sB_prev = jnp.zeros((0,), U0.dtype)
    if prep.static.kind != "none":
        # v^{-1/2} ~ V0 - dt a0 / 2
        sB_prev = boundary_values(prep, loads, s_prev, -dt)
        a0, _ = _accel_damped(prep, loads, U0, s_prev, sB_prev, 0.0)
        s_prev = U0 - dt * V0 + 0.5 * dt * dt * a0
        sB_prev = boundary_values(prep, loads, s_prev, -dt)
    return State(s_prev, U0, sB_prev, jnp.int32(0), jnp.int32(0), jnp.int32(-1))


def record(prep, loads, observe, state: State):
    """What a saved frame stores: ``[N, dim]`` displacement or ``observe(t, u)``."""
    t = state.step * prep.static.dt
    u = full_field(prep, state.s_cur, boundary_values(prep, loads, state.s_cur, t))
    return observe(t, u) if observe is not None else u
