"""Explicit elastodynamics: central differences on the condensed system (paper eqs. 12-17).

    rho (s_I^{n+1} - 2 s_I^n + s_I^{n-1}) / dt^2 = K_II s_I^n + K_IB s_B^n + b_I(t_n),
    s_B^n = K_BB^{-1} (g(t_n) - K_BI s_I^n)

(leapfrog). The loop runs as ``lax.scan`` over saved frames inside jitted chunks; between chunks
the host checks for blow-up, so a long run keeps every frame computed before a failure.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import math
import sys
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse.linalg as spla

from ._checks import eager, is_traced
from ._condense import blocks, condensed_operator
from ._discretize import Discretization
from ._problem import evaluate
from ._solve import as_discretization, body_force_at, boundary_rhs, resolve, stress
from ._stabilize import (
    DEFAULT_STABILIZATION,
    as_stabilization,
    damped_critical_dt,
    laplacian_damping,
    resolve_stabilization,  # fmt: skip
)

__all__ = ["Trajectory", "simulate", "critical_dt", "SAFETY", "GROWTH_BOUND"]

SAFETY = 0.9  # dt = SAFETY * critical step when dt is None
GROWTH_BOUND = 1e6  # a state larger than this times the problem's displacement scale has blown up
GROWTH_WARN = 10.0  # warn when a known spectrum predicts more than e^10 amplification
SIMULATE_CACHE = 16  # compiled chunks kept per discretisation (least recently used dropped)


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["times", "displacement", "observed", "result", "failed_step"],
    meta_fields=["disc", "material", "dt", "n_steps"],
)
@dataclasses.dataclass(frozen=True)
class Trajectory:
    """Result of :func:`simulate`.

    Attributes:
        times: ``[T]`` saved times (every ``save_every``-th step, the first and the last).
        displacement: ``[T, N, dim]`` frames, boundary values included (None with ``observe``).
        observed: what ``observe(t, u)`` returned, stacked over saved times, or None.
        result: 0 ok, 1 non-finite state, 2 growth past the bound.
        failed_step: first failing step, -1 if none. Inside jit the frames after it are NaN;
            outside jit (``err.trajectory``, or ``throw=False``) the trajectory stops at the last
            frame saved before it.
        dt: the step used; n_steps: the number of steps planned.
    """

    times: jax.Array
    displacement: jax.Array | None
    observed: object
    result: jax.Array
    failed_step: jax.Array
    disc: Discretization = None
    material: object = None
    dt: float = 0.0
    n_steps: int = 0

    def stress(self, i: int):
        """``[N, dim, dim]`` stress at saved frame i."""
        if self.displacement is None:
            raise ValueError("Trajectory.stress: frames were not stored (observe= was given).")
        return stress(self.disc, self.displacement[i], self.material)


def _full(disc, bl, s_I, s_B):
    u = jnp.zeros((disc.n * disc.dim,), s_I.dtype).at[bl.I].set(s_I).at[bl.B].set(s_B)
    return u.reshape(disc.n, disc.dim)


def _g_boundary(disc, bl, bcs, t, loc):
    gT, gV = boundary_rhs(disc, bcs, t)
    g = jnp.zeros((len(bl.B),), disc.points.dtype)
    return g.at[loc["t"]].set(gT).at[loc["v"]].set(gV)


def _interior_force(disc, body_force, t):
    return body_force_at(disc, body_force, t).reshape(-1)


def _initial(value, x, dim):
    if value is None:
        return jnp.zeros_like(x)
    if callable(value):
        return evaluate(lambda y, t: value(y), x, 0.0, dim)
    v = jnp.asarray(value, x.dtype)
    if v.shape != x.shape:
        raise ValueError(f"initial condition has shape {v.shape}; expected {x.shape}.")
    return v


def _displacement_scale(disc, material, bcs, body_force, t_end, u0, v0):
    """A characteristic displacement, for the growth bound (host; None if traced).

    The loads are sampled at 1025 times (a jitted ``vmap`` over time, compiled once per load
    set), so a short pulse in a long run is not missed; loads that cannot be vmapped over t
    fall back to 33 samples.
    """
    try:
        x = disc.points
        L = float(np.max(np.ptp(np.asarray(x), axis=0)))
        E = float(material.E)
        c = float(material.wave_speed(disc.dim))
        nB = max(len(disc.plan.t_particle) + len(disc.plan.v_particle), 1)
        # a fixed count (not tied to n_steps) so the eager ops are compiled once per size
        n_t = int(min(1025, max(33, 20_000_000 // (nB + len(disc.plan.interior)))))

        def peaks(t):
            gT, gV = boundary_rhs(disc, bcs, t)
            out = [jnp.max(jnp.abs(gV), initial=0.0), jnp.max(jnp.abs(gT), initial=0.0) * L / E]
            if body_force is not None:
                out.append(jnp.max(jnp.abs(body_force_at(disc, body_force, t))) * L * L / E)
            return jnp.max(jnp.stack(out))

        ts = np.linspace(0.0, float(t_end), max(n_t, 2))
        cache = disc._cache.setdefault("scale", collections.OrderedDict())
        key = (id(bcs), id(body_force), L / E)
        try:
            if key not in cache:  # compiled once per load set (the closure keeps bcs alive)
                cache[key] = jax.jit(lambda t: jnp.max(jax.vmap(peaks)(t)))
                while len(cache) > SIMULATE_CACHE:
                    cache.popitem(last=False)
            scale = float(cache[key](jnp.asarray(ts, x.dtype)))
        except (jax.errors.ConcretizationTypeError, TypeError, ValueError):
            cache.pop(key, None)
            scale = max(float(peaks(float(t))) for t in np.linspace(0.0, float(t_end), 33))
        scale = max(scale, float(jnp.max(jnp.abs(u0))), float(jnp.max(jnp.abs(v0))) * L / c)
        return scale if scale > 0 else 1.0
    except (jax.errors.ConcretizationTypeError, TypeError):
        return None


def critical_dt(problem_or_disc, material=None, stabilization=DEFAULT_STABILIZATION) -> float:
    """The explicit-step limit of :func:`simulate` with the same ``stabilization`` (host-only).

    Undamped (``stabilization=None``) it is ``2 / omega_max``, where ``omega_max^2`` is the
    largest eigenvalue magnitude of the condensed operator ``K~ / rho``, found by
    ``scipy.sparse.linalg.eigs`` on a matrix-free operator (no dense eigensolve, no K~).
    With a stabilisation (velocity damping of largest rate ``c_d``, lagged half a step) the
    limit is the root of ``omega_max^2 dt^2 + 2 c_d dt = 4``: for Caughey / Rayleigh damping
    ``c_d = beta omega_max^(2p)`` (exact per mode); for hyperviscosity ``c_d`` is the largest
    eigenvalue magnitude of the damping operator (ARPACK), a conservative combination. The
    default is simulate's default (``"caughey"``, about 0.45-0.7 of ``2 / omega_max``), so
    ``simulate(disc, t, dt=c * critical_dt(disc))`` is accepted for every ``c <= 1``.
    """
    disc = as_discretization(problem_or_disc)
    material, _, _ = resolve(disc, material, None, None)
    if is_traced((material.E, material.nu, material.rho)):
        raise ValueError("critical_dt is host-only: pass concrete material values.")
    key = (float(material.E), float(material.nu), float(material.rho), material.plane)
    cache = disc._cache.setdefault("critical_dt", {})
    nI = len(blocks(disc.structure).I)
    v0 = np.random.default_rng(0).standard_normal(nI)
    if key not in cache:
        # under an outer jit (e.g. jax.jit(jax.grad(loss)) around simulate) the concrete
        # set-up must run eagerly, not be staged into the caller's trace
        with eager():
            cache[key] = _critical_dt(disc, material)
    res = resolve_stabilization(disc, material, stabilization)
    if res.kind == "none":
        return cache[key]
    skey = key + res.key
    if skey not in cache:
        omega = 2.0 / cache[key]
        if res.kind in ("rayleigh", "caughey"):
            c_d = res.beta * omega ** (2 * res.p)  # exact per mode: C = beta (-A)^p
        else:
            with eager():
                C = damping_matvec(disc, material, res)
                Cop = spla.LinearOperator((nI, nI), dtype=np.float64,
                                          matvec=lambda v: np.asarray(C(jnp.asarray(v))))
                c_d = abs(complex(spla.eigs(Cop, k=1, which="LM", v0=v0, tol=1e-4,
                                            ncv=min(nI - 1, 20), maxiter=20000,
                                            return_eigenvectors=False)[0]))  # fmt: skip
        cache[skey] = damped_critical_dt(omega, c_d)
    return cache[skey]


def damping_matvec(disc, material, res):
    """``v_I -> C v_I``: the homogeneous damping operator on interior velocities (JAX).

    Boundary velocities follow from the boundary rows with g = 0, as in the stepping.
    """
    lam, mu = material.lame(disc.dim)
    boundary, force = condensed_operator(disc.structure, disc.d2, disc.d1, lam, mu)
    bl = blocks(disc.structure)
    nB = len(bl.B)
    rho = jnp.asarray(material.rho)
    damp = laplacian_damping(disc, res) if res.kind == "hyperviscosity" else None

    @jax.jit
    def C(v_I):
        zero = jnp.zeros((nB,), v_I.dtype)
        v_B = boundary(v_I, zero)
        if res.kind in ("rayleigh", "caughey"):  # C v = beta (-A)^p v
            w = v_I
            for _ in range(res.p):
                w = -force(w, boundary(w, zero)) / rho
            return res.beta * w
        if res.kind == "hyperviscosity":
            return -damp(_full(disc, bl, v_I, v_B)).reshape(-1)[bl.I]
        return jnp.zeros_like(v_I)

    return C


def _critical_dt(disc, material):
    op = _condensed_matvec(disc, material)
    nI = len(blocks(disc.structure).I)
    if nI <= 64:  # ARPACK needs ncv < nI; a dense eigensolve is instant here
        lam = np.linalg.eigvals(dense_condensed(disc, material))
        return 2.0 / math.sqrt(float(np.max(np.abs(lam))))
    A = spla.LinearOperator((nI, nI), matvec=lambda v: np.asarray(op(jnp.asarray(v))),
                           dtype=np.float64)
    v0 = np.random.default_rng(0).standard_normal(nI)
    # tol 1e-4 with 20 Arnoldi vectors: on the 2D bar at N = 1e4 |lambda| agreed with tol 1e-6 /
    # 40 vectors to 2.5e-7 relative, with 252 matvecs instead of 322: 0.81 s against 1.24 s on a
    # quiet machine (`python benchmarks/probes.py arpack`).
    lam = spla.eigs(A, k=1, which="LM", v0=v0, tol=1e-4, return_eigenvectors=False,
                    ncv=min(nI - 1, 20), maxiter=20000)  # fmt: skip
    return 2.0 / math.sqrt(abs(complex(lam[0])))


def _condensed_matvec(disc, material):
    lam, mu = material.lame(disc.dim)
    boundary, force = condensed_operator(disc.structure, disc.d2, disc.d1, lam, mu)
    nB = len(blocks(disc.structure).B)
    rho = jnp.asarray(material.rho)

    @jax.jit
    def op(s_I):
        s_B = boundary(s_I, jnp.zeros((nB,), s_I.dtype))
        return force(s_I, s_B) / rho

    return op


def simulate(
    problem_or_disc,
    t_end,
    dt=None,
    save_every: int = 1,
    material=None,
    bcs=None,
    body_force=None,
    u0=None,
    v0=None,
    observe=None,
    throw: bool = True,
    stabilization=DEFAULT_STABILIZATION,
    *,
    chunk: int | None = None,
    progress: bool = False,
    checkpoint: bool = True,
) -> Trajectory:
    """Central-difference time stepping of the condensed collocated system.

    Args:
        problem_or_disc: a problem or discretisation.
        t_end: end time (static). ``n_steps = ceil(t_end / dt)``; the step used is
            ``t_end / n_steps``.
        dt: time step (static); None takes ``SAFETY * critical_dt``. A dt above the critical
            step raises ``ValueError``.
        save_every: store every ``save_every``-th step (the first and last always).
        material, bcs, body_force: per-call replacements (traced values allowed).
        u0, v0: initial displacement and velocity: ``[N, dim]`` arrays or ``f(x) -> [n, dim]``;
            interior values are used, boundary values follow from the BCs.
        observe: optional ``f(t, u) -> pytree`` stored instead of the frames.
        throw: outside jit, raise ``RuntimeError`` on blow-up (the frames computed so far are
            attached as ``err.trajectory``).
        stabilization: ``"caughey"`` (the default), ``"rayleigh"``, ``"hyperviscosity"``, an
            :class:`mfpm_jax.Stabilization`, or None / ``"none"`` for the plain scheme: a
            velocity damping ``s'' = A s - C v`` with the half-step velocity
            ``v = (s^n - s^{n-1}) / dt`` (``mfpm_jax/_stabilize.py``). The default is the
            Caughey member ``C = beta A^2``, ``beta = 0.06 h^3 / c^3``: it removes every growing
            mode of the dynamic scenes at their default k (structured and 0.2-jittered), keeps
            second order (an O(h^3) term), and costs one extra force evaluation per step and a
            ~35 % shorter critical step. Measured costs of each option are in
            benchmarks/README.md, "Stability". No damping removes the positive real eigenvalues
            of k = 9 stencils on jittered layouts. The dt check and ``dt=None`` use the damped
            critical step, ``critical_dt(disc, stabilization=...)``.
        chunk: saved frames per jitted chunk (host checks and progress between chunks).
        progress: print a progress bar on stderr.
        checkpoint: ``jax.checkpoint`` each saved group of steps, and blocks of about
            sqrt(saves) groups, so that reverse-mode memory grows like the square root of the
            number of steps (plus the saved outputs) instead of linearly.

    Returns:
        :class:`Trajectory`.
    """
    disc = as_discretization(problem_or_disc)
    material, bcs, body_force = resolve(disc, material, bcs, body_force)
    t_end = float(t_end)
    if not (t_end > 0 and math.isfinite(t_end)):
        raise ValueError(f"simulate: `t_end` = {t_end}; use a finite time > 0.")
    if isinstance(save_every, bool) or int(save_every) != save_every or save_every < 1:
        raise ValueError(f"simulate: `save_every` = {save_every!r}; use an int >= 1.")
    save_every = int(save_every)
    base = disc.problem.material  # the check uses the problem's concrete material (API.md)
    stab = as_stabilization(stabilization)
    res = resolve_stabilization(disc, base, stab)
    dt_crit = critical_dt(disc, base, stab)
    if dt is None:
        dt = SAFETY * dt_crit
    dt = float(dt)
    if not dt > 0:
        raise ValueError(f"simulate: `dt` = {dt}; use dt > 0 or dt=None.")
    if dt > dt_crit * (1 + 1e-9):
        raise ValueError(
            f"simulate: `dt` = {dt:.4g} exceeds the critical step {dt_crit:.4g} of the "
            f"condensed operator with stabilization={res.kind!r} (critical_dt(disc, "
            f"stabilization={res.kind!r})); use dt <= {dt_crit:.4g} or dt=None"
            + (", or stabilization=None for the undamped step "
               f"{critical_dt(disc, base, None):.4g}." if res.kind != "none" else ".")
        )
    n_steps = max(1, math.ceil(t_end / dt - 1e-9))
    dt = t_end / n_steps
    key = (float(base.E), float(base.nu), float(base.rho), base.plane) + res.key
    spec = disc._cache.get("spectrum", {}).get(key)
    if spec is not None and spec.growth_rate * t_end > GROWTH_WARN:
        warnings.warn(
            f"simulate: the condensed operator has a mode growing at {spec.growth_rate:.3g} per "
            f"unit time, so a run to t_end = {t_end:g} amplifies it by about "
            f"e^{spec.growth_rate * t_end:.1f}; expect blow-up. Use the default "
            f"stabilization='caughey' (with k >= 13 on jittered layouts), symmetric stencils "
            f"(complete neighbour shells) and kernel weights, or shorten the run.", RuntimeWarning,
            stacklevel=2,
        )

    bl = blocks(disc.structure)
    plan, dim = disc.plan, disc.dim
    locmap = np.empty(disc.n * dim, np.int64)
    locmap[bl.B] = np.arange(len(bl.B))
    loc = {"t": locmap[plan.t_particle * dim + plan.t_slot],
           "v": locmap[plan.v_particle * dim + plan.v_slot]}  # fmt: skip
    x = disc.points
    U0, V0 = _initial(u0, x, dim).reshape(-1)[bl.I], _initial(v0, x, dim).reshape(-1)[bl.I]
    scale = _displacement_scale(disc, material, bcs, body_force, t_end, U0, V0)
    bound = jnp.inf if scale is None else GROWTH_BOUND * scale
    lam, mu = material.lame(dim)
    rho = jnp.asarray(material.rho)
    params = (jnp.asarray(lam, x.dtype), jnp.asarray(mu, x.dtype), jnp.asarray(rho, x.dtype),
              jnp.asarray(bound, x.dtype))  # fmt: skip

    def operator(p):
        # Matrix values and the K_BB factor/inverse are built once per chunk, outside the
        # step loop: p = (lam, mu, rho, bound).
        return condensed_operator(disc.structure, disc.d2, disc.d1, p[0], p[1]), p[2], p[3]

    def accel(op, s_I, t):
        (boundary, force), rho_, _ = op
        s_B = boundary(s_I, _g_boundary(disc, bl, bcs, t, loc))
        return (force(s_I, s_B) + _interior_force(disc, body_force, t)) / rho_, s_B

    damp = laplacian_damping(disc, res) if res.kind == "hyperviscosity" else None
    beta = res.beta

    def accel_damped(op, s_cur, s_prev, sB_prev, t):
        # The damping acts on the half-step velocity v^{n-1/2} (boundary values included), so
        # the step stays explicit. Caughey C = beta (-A)^p (Rayleigh: p = 1): w = (-A)^(p-1) v,
        # the first A with v's true boundary values, later ones with homogeneous boundary data;
        # then A s - C v = A (s + beta w) shares the step's force evaluation.
        (boundary, force), rho_, _ = op
        s_B = boundary(s_cur, _g_boundary(disc, bl, bcs, t, loc))
        v_I, v_B = (s_cur - s_prev) / dt, (s_B - sB_prev) / dt
        f = _interior_force(disc, body_force, t)
        if res.kind in ("rayleigh", "caughey"):
            w_I, w_B = v_I, v_B
            for i in range(res.p - 1):
                w_I = -force(w_I, w_B) / rho_
                w_B = boundary(w_I, jnp.zeros_like(w_B))
            return (force(s_cur + beta * w_I, s_B + beta * w_B) + f) / rho_, s_B
        a = (force(s_cur, s_B) + f) / rho_
        return a + damp(_full(disc, bl, v_I, v_B)).reshape(-1)[bl.I], s_B

    def record(t, s_I, s_B):
        u = _full(disc, bl, s_I, s_B)
        return observe(t, u) if observe is not None else u

    def one_step(op, carry):
        # carry: s_prev [nI], s_cur [nI], status [] int32, failed [] int32, step [] int32,
        #        sB_prev [nB] (boundary values of s_prev; [0] without damping)
        s_prev, s_cur, status, failed, step, sB_prev = carry
        if res.kind == "none":
            a, sB_cur = accel(op, s_cur, step * dt)
        else:
            a, sB_cur = accel_damped(op, s_cur, s_prev, sB_prev, step * dt)
        s_next = 2 * s_cur - s_prev + dt * dt * a
        finite = jnp.all(jnp.isfinite(s_next))
        big = jnp.max(jnp.abs(s_next)) > op[2]
        new = jnp.where(finite, jnp.where(big, 2, 0), 1)
        fail_now = (status == 0) & (new > 0)
        status = jnp.where(status == 0, new, status).astype(jnp.int32)
        failed = jnp.where(fail_now, step + 1, failed).astype(jnp.int32)
        s_next = jnp.where(status > 0, jnp.nan, s_next)
        sB_cur = sB_cur if res.kind != "none" else sB_prev
        return (s_cur, s_next, status, failed, step + 1, sB_cur)

    def group(op, carry, n):
        return jax.lax.fori_loop(0, n, lambda _, c: one_step(op, c), carry)

    def chunk_fn(p, carry, m):
        op = operator(p)

        def saved_group(c, _):
            g = functools.partial(group, op, n=save_every)
            c = (jax.checkpoint(g) if checkpoint else g)(c)
            _, s_B = accel(op, c[1], c[4] * dt)
            return c, record(c[4] * dt, c[1], s_B)

        if not checkpoint or m < 4:
            return jax.lax.scan(saved_group, carry, None, length=m)
        # Two-level (sqrt) checkpointing: reverse mode keeps the carry at the start of each of
        # ~sqrt(m) blocks, then replays one block at a time, so its memory grows like
        # sqrt(n_steps) carries plus the saved outputs (benchmarks/gradients.py).
        b = math.isqrt(m)
        nb, r = divmod(m, b)
        block = jax.checkpoint(lambda c, _: jax.lax.scan(saved_group, c, None, length=b))
        carry, out = jax.lax.scan(block, carry, None, length=nb)
        out = jax.tree_util.tree_map(lambda v: v.reshape((nb * b,) + v.shape[2:]), out)
        if r:
            carry, tail = jax.lax.scan(saved_group, carry, None, length=r)
            out = jax.tree_util.tree_map(lambda a, t: jnp.concatenate([a, t]), out, tail)
        return carry, out

    def start_fn(p, U0, V0):
        # s^{-1} from a Taylor step so that the scheme is second order with v0
        op0 = operator(p)
        a0, sB0 = accel(op0, U0, 0.0)
        s_prev = U0 - dt * V0 + 0.5 * dt * dt * a0
        sB_prev = jnp.zeros((0,), U0.dtype)
        if res.kind != "none":
            # redo the Taylor start with the damped acceleration (v^{-1/2} ~ V0 - dt a0 / 2)
            bnd = op0[0][0]
            sB_prev = bnd(s_prev, _g_boundary(disc, bl, bcs, -dt, loc))
            a0, _ = accel_damped(op0, U0, s_prev, sB_prev, 0.0)
            s_prev = U0 - dt * V0 + 0.5 * dt * dt * a0
            sB_prev = bnd(s_prev, _g_boundary(disc, bl, bcs, -dt, loc))
        carry = (s_prev, U0, jnp.int32(0), jnp.int32(-1), jnp.int32(0), sB_prev)
        frame = jax.tree_util.tree_map(lambda v: v[None], record(jnp.asarray(0.0), U0, sB0))
        return carry, frame

    def tail_fn(p, carry, n):
        # the steps after the last full saved group, and the final frame
        op = operator(p)
        carry = group(op, carry, n)
        _, s_B = accel(op, carry[1], carry[4] * dt)
        return carry, jax.tree_util.tree_map(lambda v: v[None],
                                             record(carry[4] * dt, carry[1], s_B))  # fmt: skip

    times = [np.zeros(1)]
    n_saves, rest = divmod(n_steps, save_every)
    traced = is_traced((U0, V0, params, x))
    # Traced (under grad/jit/vmap) there is no host to report to between chunks, so one chunk
    # holds every saved frame and the checkpointing above spans the whole run.
    chunk = chunk or (max(n_saves, 1) if traced else max(1, min(n_saves, 200)))
    if traced:
        run_chunk, run_start, run_tail = chunk_fn, start_fn, tail_fn
    else:
        # One compiled chunk per (discretisation, loads, observer, dt, save_every): repeated
        # calls with new material values reuse it. The entry's closure keeps bcs, body_force
        # and observe alive, so their ids cannot be reused while it is cached; the LRU bound
        # stops a loop that passes fresh load closures from holding every compiled chunk.
        key = (id(bcs), id(body_force), id(observe), dt, save_every, checkpoint, res.key)
        lru = disc._cache.setdefault("simulate", collections.OrderedDict())
        if key not in lru:
            lru[key] = (jax.jit(chunk_fn, static_argnums=2), jax.jit(start_fn),
                        jax.jit(tail_fn, static_argnums=2))  # fmt: skip
            while len(lru) > SIMULATE_CACHE:
                lru.popitem(last=False)
        lru.move_to_end(key)
        run_chunk, run_start, run_tail = lru[key]
    carry, frame0 = run_start(params, U0, V0)
    frames = [frame0]

    done, t0 = 0, time.perf_counter()
    fail_msg = None
    while done < n_saves:
        m = min(chunk, n_saves - done)
        carry, out = run_chunk(params, carry, m)
        frames.append(out)
        times.append((done + 1 + np.arange(m)) * save_every * dt)
        done += m
        if progress and not traced:
            _bar(done / max(n_saves, 1), time.perf_counter() - t0)
        if not traced and int(carry[2]) != 0:
            fail_msg = int(carry[2])
            break
    if rest and fail_msg is None:
        carry, frame = run_tail(params, carry, rest)
        frames.append(frame)
        times.append(np.array([n_steps * dt]))
    if progress and not traced:
        sys.stderr.write("\n")
    stacked = jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *frames)
    times = np.concatenate(times)
    if fail_msg is not None:  # keep the frames saved before the failing step (all finite)
        keep = max(int(np.searchsorted(times, (int(carry[3]) - 0.5) * dt)), 1)
        times = times[:keep]
        stacked = jax.tree_util.tree_map(lambda v: v[:keep], stacked)
    traj = Trajectory(
        jnp.asarray(times), None if observe is not None else stacked,
        stacked if observe is not None else None, carry[2], carry[3], disc, material, dt, n_steps,
    )  # fmt: skip
    if fail_msg is not None and throw:
        what = "a non-finite state" if fail_msg == 1 else (
            f"the displacement grew past {GROWTH_BOUND:.0e} x its scale {scale:.3g}")
        err = RuntimeError(
            f"simulate: {what} at step {int(carry[3])} (t = {int(carry[3]) * dt:.4g}) with "
            f"dt = {dt:.4g}; the critical step is {dt_crit:.4g}. The semi-discrete operator "
            f"may have growing modes (mf.stability.spectrum); frames so far are in "
            f"err.trajectory."
        )
        err.trajectory = traj
        raise err
    return traj


def _bar(frac, elapsed):
    w = 30
    k = int(round(w * frac))
    eta = elapsed / frac - elapsed if frac > 0 else 0.0
    sys.stderr.write(f"\r[{'#' * k}{'.' * (w - k)}] {100 * frac:5.1f}%  eta {eta:6.1f} s")
    sys.stderr.flush()


def dense_condensed(problem_or_disc, material=None) -> np.ndarray:
    """The dense condensed operator ``K~ / rho`` on interior dofs (small problems only).

    Built column by column from the matrix-free operator, for spectra and tests.
    """
    disc = as_discretization(problem_or_disc)
    material, _, _ = resolve(disc, material, None, None)
    nI = len(blocks(disc.structure).I)
    if nI > 20000:
        raise ValueError(f"dense_condensed: {nI} interior dofs is too many for a dense matrix.")
    op = _condensed_matvec(disc, material)
    cols = jax.vmap(op, in_axes=1, out_axes=1)(jnp.eye(nI, dtype=disc.points.dtype))
    return np.asarray(cols)
