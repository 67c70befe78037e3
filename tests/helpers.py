"""Shared test helpers (plain functions; pytest puts tests/ on sys.path)."""

import itertools
import math

import jax
import numpy as np
import scipy.sparse as sp

from mfpm_jax._assembly import matrix_values
from mfpm_jax._condense import blocks
from mfpm_jax._solve import boundary_rhs

AX = "xyz"


def backend_compiles(fn):
    """``(fn(), number of XLA backend compiles while it ran)``."""
    compiles = []

    def listen(event, duration, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(duration)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        out = fn()
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    return out, len(compiles)


# The report keys API.md promises, in its order (the JSON of every scene and of the CLI).
API_KEYS = [
    "scene",
    "dim",
    "n_particles",
    "k",
    "weights",
    "errors",
    "quantities",
    "timings",
    "dt",
    "n_steps",
    "stable",
    "growth_rate",
]


def dense_blocks(disc):
    """``(K_II, K_IB, K_BI, K_BB)`` of the assembled collocation matrix, dense numpy."""
    mat, dim = disc.problem.material, disc.dim
    lam, mu = mat.lame(dim)
    data = np.asarray(
        matrix_values(disc.structure.pattern, disc.plan, disc.d2, disc.d1, lam, mu, dim)
    )
    p = disc.structure.pattern
    K = sp.csr_matrix((data, p.indices, p.indptr), shape=p.shape).toarray()
    bl = blocks(disc.structure)
    I, B = bl.I, bl.B
    return K[np.ix_(I, I)], K[np.ix_(I, B)], K[np.ix_(B, I)], K[np.ix_(B, B)]


def polynomial(dim, degree, seed=3):
    """A random polynomial with every monomial of degree <= ``degree``, differentiated by
    hand: ``f(x, alpha)`` is its ``alpha``-th partial derivative at ``[n, dim]`` points."""
    exps = [e for e in itertools.product(range(degree + 1), repeat=dim) if sum(e) <= degree]
    c = np.random.default_rng(seed).normal(size=len(exps))

    def f(x, alpha=(0,) * dim):
        out = np.zeros(len(x))
        for ci, e in zip(c, exps):
            if all(ea >= aa for ea, aa in zip(e, alpha)):
                factor = np.prod([math.perm(ea, aa) for ea, aa in zip(e, alpha)])
                out += ci * factor * np.prod([x[:, a] ** (e[a] - alpha[a]) for a in range(dim)], 0)
        return out

    return f


def polynomial_derivatives(f, x, dim):
    """Values (``"value"``) and first and second derivatives of :func:`polynomial`'s ``f``."""
    unit = lambda *axes: tuple(sum(1 for b in axes if b == a) for a in range(dim))
    out = {"value": f(x)} | {AX[a]: f(x, unit(a)) for a in range(dim)}
    for a, b in itertools.combinations_with_replacement(range(dim), 2):
        out["".join(sorted(AX[a] + AX[b]))] = f(x, unit(a, b))
    return out


def fitted_order(ns, errs, dim):
    """Fitted slope of log(error) against log(h), with ``h = N^(-1/dim)``."""
    h = np.asarray(ns, float) ** (-1.0 / dim)
    return np.polyfit(np.log(h), np.log(errs), 1)[0]


def reference_trajectory(disc, dt, n_steps, beta=0.0):
    """Leapfrog on the full collocated system, boundary rows solved densely every step.

    ``beta > 0``: the Caughey p = 2 damping of simulate's default, written out densely: the
    half-step velocity v (boundary values included), w = -(K v)/rho on the interior with
    homogeneous boundary rows for w, and a = (K (s + beta w))/rho.
    """
    mat, dim = disc.problem.material, disc.dim
    rho = float(mat.rho)
    bl = blocks(disc.structure)
    I, B = bl.I, bl.B
    KII, KIB, KBI, KBB = dense_blocks(disc)
    plan = disc.plan
    rows_t, rows_v = plan.t_particle * dim + plan.t_slot, plan.v_particle * dim + plan.v_slot
    loc = {int(d): i for i, d in enumerate(B)}

    def g(t):
        gT, gV = boundary_rhs(disc, disc.problem.bcs, t)
        out = np.zeros(len(B))
        out[[loc[int(r)] for r in rows_t]] = np.asarray(gT)
        out[[loc[int(r)] for r in rows_v]] = np.asarray(gV)
        return out

    def sB_of(sI, t):
        return np.linalg.solve(KBB, g(t) - KBI @ sI)

    def acc(s_cur, s_prev, t, damped=True):
        sB = sB_of(s_cur, t)
        if beta == 0.0 or not damped:
            return (KII @ s_cur + KIB @ sB) / rho
        tp = t - dt
        vI, vB = (s_cur - s_prev) / dt, (sB - sB_of(s_prev, tp)) / dt
        wI = -(KII @ vI + KIB @ vB) / rho
        wB = np.linalg.solve(KBB, -KBI @ wI)
        return (KII @ (s_cur + beta * wI) + KIB @ (sB + beta * wB)) / rho

    s_cur = np.zeros(len(I))
    s_prev = s_cur + 0.5 * dt * dt * acc(s_cur, None, 0.0, damped=False)
    if beta:
        # the plain Taylor start is redone once with the damped acceleration (as simulate does)
        s_prev = s_cur + 0.5 * dt * dt * acc(s_cur, s_prev, 0.0)
    frames = []
    for n in range(n_steps):
        a = acc(s_cur, s_prev, n * dt)
        s_prev, s_cur = s_cur, 2 * s_cur - s_prev + dt * dt * a
        u = np.zeros(disc.n * dim)
        u[I], u[B] = s_cur, sB_of(s_cur, (n + 1) * dt)
        frames.append(u.reshape(disc.n, dim))
    return np.array(frames)


def stop_after(n_chunks, exc=KeyboardInterrupt):
    """A ``progress`` callback that raises ``exc`` at its ``n_chunks``-th call (an interrupt
    after that many chunks)."""
    calls = []

    def progress(step, n_steps):
        calls.append(step)
        if len(calls) == n_chunks:
            raise exc

    return progress
