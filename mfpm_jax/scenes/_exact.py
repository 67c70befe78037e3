"""Exact solutions of the benchmark scenes (METHOD.md section 3), in ``jax.numpy``.

Every function is traceable (``jit``, ``grad``, ``vmap``) and keeps the dtype of its input, so
it gives float64 when ``jax_enable_x64`` is on. Positions ``x`` are ``[..., dim]`` arrays
(typically ``[n, dim]``); displacements come back as ``[..., dim]`` and stresses as
``[..., dim, dim]``. Times ``t`` broadcast against the leading axes of ``x``.

The elasticity helpers (:func:`stress_from_displacement`,
:func:`body_force_from_displacement`) differentiate any displacement field with
``jax.jacfwd``; nothing is derived by hand there.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import erf

__all__ = [
    "kirsch_stress",
    "kirsch_displacement",
    "lame_displacement",
    "lame_stress",
    "bar_load",
    "bar_stress_xx",
    "bar_displacement_x",
    "annulus_displacement",
    "annulus_velocity",
    "annulus_stress",
    "annulus_body_force",
    "lame_parameters",
    "stress_from_displacement",
    "body_force_from_displacement",
    "rod_displacement",
    "rod_strain",
    "rod_rhs",
    "rod_frequencies",
]


def _float(x):
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


# --------------------------------------------------------------------------------------------
# Kirsch plate (plane elasticity, infinite plate with a hole under uniaxial tension sigma0 in x)
# --------------------------------------------------------------------------------------------


@jax.jit
def kirsch_stress(x, sigma0=100.0, a=0.2):
    """Exact Kirsch stress field (independent of the plane-stress / plane-strain choice).

    Args:
        x: ``[n, 2]`` positions (r > 0).
        sigma0: remote tension along x.
        a: hole radius.

    Returns:
        ``[n, 2, 2]`` Cartesian stress tensors.
    """
    x = _float(x)
    X, Y = x[..., 0], x[..., 1]
    r2 = X * X + Y * Y
    c2 = (X * X - Y * Y) / r2  # cos 2 theta
    s2 = 2.0 * X * Y / r2  # sin 2 theta
    c4 = c2 * c2 - s2 * s2
    s4 = 2.0 * s2 * c2
    ar2 = a * a / r2
    ar4 = ar2 * ar2
    sxx = sigma0 * (1.0 - ar2 * (1.5 * c2 + c4) + 1.5 * ar4 * c4)
    syy = sigma0 * (-ar2 * (0.5 * c2 - c4) - 1.5 * ar4 * c4)
    sxy = sigma0 * (-ar2 * (0.5 * s2 + s4) + 1.5 * ar4 * s4)
    return jnp.stack([jnp.stack([sxx, sxy], -1), jnp.stack([sxy, syy], -1)], -2)


def _kappa(nu, plane: str, func: str):
    if plane == "stress":
        return (3.0 - nu) / (1.0 + nu)
    if plane == "strain":
        return 3.0 - 4.0 * nu
    raise ValueError(f"{func}: plane={plane!r} must be 'stress' or 'strain'.")


@functools.partial(jax.jit, static_argnames=("plane",))
def kirsch_displacement(x, E=1e5, nu=0.33, sigma0=100.0, a=0.2, plane="stress"):
    """Exact Kirsch displacement field.

    ``mu = E / (2 (1 + nu))``; ``kappa = (3 - nu)/(1 + nu)`` (plane stress) or ``3 - 4 nu``
    (plane strain). It is the classical field, with
    ``u_x = 0`` on ``x = 0`` and ``u_y = 0`` on ``y = 0`` (the symmetry edges).

    Args:
        x: ``[n, 2]`` positions (r > 0).
        E: Young's modulus.
        nu: Poisson's ratio.
        sigma0: remote tension along x.
        a: hole radius.
        plane: ``"stress"`` or ``"strain"``.

    Returns:
        ``[n, 2]`` displacements.
    """
    kappa = _kappa(nu, plane, "kirsch_displacement")
    mu = E / (2.0 * (1.0 + nu))
    x = _float(x)
    X, Y = x[..., 0], x[..., 1]
    r2 = X * X + Y * Y
    c3r3 = X * (X * X - 3.0 * Y * Y)  # r^3 cos 3 theta
    s3r3 = Y * (3.0 * X * X - Y * Y)  # r^3 sin 3 theta
    k = sigma0 * a / (8.0 * mu)
    # (r/a) cos = X/a, (a/r) cos = a X/r^2, (a/r) cos3 = a c3r3/r^4, (a/r)^3 cos3 = a^3 c3r3/r^6
    ux = k * (
        (kappa + 1.0) * X / a
        + 2.0 * ((1.0 + kappa) * a * X / r2 + a * c3r3 / (r2 * r2))
        - 2.0 * a**3 * c3r3 / (r2 * r2 * r2)
    )
    uy = k * (
        (kappa - 3.0) * Y / a
        + 2.0 * ((1.0 - kappa) * a * Y / r2 + a * s3r3 / (r2 * r2))
        - 2.0 * a**3 * s3r3 / (r2 * r2 * r2)
    )
    return jnp.stack([ux, uy], -1)


# --------------------------------------------------------------------------------------------
# Lame: thick-walled sphere under internal pressure
# --------------------------------------------------------------------------------------------


@jax.jit
def lame_displacement(x, E=1.0, nu=0.3, p=1.0, ri=1.0, ro=2.0):
    """Exact displacement of the hollow sphere ``ri <= r <= ro`` under internal pressure p.

    ``u = u_r(r) x / r`` with ``u_r = (C/E) [(1 - 2 nu) r + (1 + nu) ro^3 / (2 r^2)]`` and
    ``C = p ri^3 / (ro^3 - ri^3)``.

    Args:
        x: ``[n, 3]`` positions (r > 0).
        E: Young's modulus.
        nu: Poisson's ratio.
        p: internal pressure (outer surface traction-free).
        ri: inner radius.
        ro: outer radius.

    Returns:
        ``[n, 3]`` displacements.
    """
    x = _float(x)
    C = p * ri**3 / (ro**3 - ri**3)
    r2 = jnp.sum(x * x, axis=-1)
    r = jnp.sqrt(r2)
    ur = (C / E) * ((1.0 - 2.0 * nu) * r + (1.0 + nu) * ro**3 / (2.0 * r2))
    return (ur / r)[..., None] * x


@jax.jit
def lame_stress(x, p=1.0, ri=1.0, ro=2.0):
    """Exact stress of the hollow sphere under internal pressure (independent of E and nu).

    ``sigma = s_tt I + (s_rr - s_tt) rhat rhat^T`` with ``s_rr = C (1 - ro^3/r^3)``,
    ``s_tt = s_pp = C (1 + ro^3/(2 r^3))``, ``C = p ri^3 / (ro^3 - ri^3)``; so
    ``s_rr(ri) = -p`` and ``s_rr(ro) = 0``.

    Args:
        x: ``[n, 3]`` positions (r > 0).
        p: internal pressure.
        ri: inner radius.
        ro: outer radius.

    Returns:
        ``[n, 3, 3]`` Cartesian stress tensors.
    """
    x = _float(x)
    C = p * ri**3 / (ro**3 - ri**3)
    r2 = jnp.sum(x * x, axis=-1)
    r3 = r2 * jnp.sqrt(r2)
    srr = C * (1.0 - ro**3 / r3)
    stt = C * (1.0 + ro**3 / (2.0 * r3))
    eye = jnp.eye(3, dtype=x.dtype)
    rr = x[..., :, None] * x[..., None, :] / r2[..., None, None]
    return stt[..., None, None] * eye + (srr - stt)[..., None, None] * rr


# --------------------------------------------------------------------------------------------
# Impulse bar (1D wave, clamped at x = 0, loaded at x = L)
# --------------------------------------------------------------------------------------------


@jax.jit
def bar_load(t, sigma0=-100.0, b=100.0, t0=0.3):
    """The end load ``sigma(t) = sigma0 exp(-b (t - t0)^2)`` (for ``t >= 0``)."""
    t = _float(t)
    return sigma0 * jnp.exp(-b * (t - t0) ** 2)


def _bar_terms(t, L, c, n_terms, func):
    if n_terms is not None:
        if isinstance(n_terms, bool) or not isinstance(n_terms, (int, np.integer)) or n_terms < 1:
            raise ValueError(f"{func}: n_terms={n_terms!r} must be a positive integer or None.")
        return int(n_terms)
    try:
        t_max = float(np.max(np.asarray(t)))
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        raise ValueError(
            f"{func}: t is traced (under jit/grad/vmap), so the number of series terms cannot "
            f"be chosen from it; pass n_terms explicitly, e.g. n_terms = "
            f"floor(c t_max / (2 L)) + 1."
        ) from None
    # Term n vanishes once (2n+1) L - x > c t; with 0 <= x <= L that holds for 2 n L > c t.
    return int(math.floor(max(t_max, 0.0) * c / (2.0 * L))) + 1


def _series_args(x1d, t, n_terms, L, c):
    x1d = _float(x1d)
    t = _float(t)
    k = jnp.arange(n_terms, dtype=jnp.result_type(x1d, t))
    sign = jnp.where(k % 2 == 0, 1.0, -1.0).astype(k.dtype)
    X = x1d[..., None]
    T = t[..., None]
    tau_m = T - ((2.0 * k + 1.0) * L - X) / c  # the wave coming from x = L
    tau_p = T - ((2.0 * k + 1.0) * L + X) / c  # its reflection off the clamped end
    return sign, tau_m, tau_p


def bar_stress_xx(x1d, t, L=1.0, c=1.0, sigma0=-100.0, b=100.0, t0=0.3, n_terms=None):
    """Exact axial stress of the bar (d'Alembert series, METHOD.md).

    ``sigma_xx = sum_n (-1)^n [f(t - ((2n+1)L - x)/c) + f(t - ((2n+1)L + x)/c)]`` with
    ``f(tau) = sigma(tau) H(tau)``.

    Args:
        x1d: positions along the bar, any shape (``x[:, 0]`` of a layout, for instance).
        t: times, broadcastable against ``x1d``.
        L: bar length.
        c: wave speed ``sqrt(E / rho)``.
        sigma0, b, t0: the load ``sigma(t) = sigma0 exp(-b (t - t0)^2)``.
        n_terms: number of series terms; None chooses ``floor(c max(t) / (2 L)) + 1``, which
            is exact (all later terms are zero). Must be given when ``t`` is traced.

    Returns:
        ``sigma_xx`` with the broadcast shape of ``x1d`` and ``t``.
    """
    N = _bar_terms(t, L, c, n_terms, "bar_stress_xx")
    return _bar_stress_series(x1d, t, L, c, sigma0, b, t0, N)


@functools.partial(jax.jit, static_argnames=("N",))
def _bar_stress_series(x1d, t, L, c, sigma0, b, t0, N):
    sign, tau_m, tau_p = _series_args(x1d, t, N, L, c)

    def f(tau):
        return jnp.where(tau > 0, bar_load(tau, sigma0, b, t0), 0.0)

    return jnp.sum(sign * (f(tau_m) + f(tau_p)), axis=-1)


def bar_displacement_x(x1d, t, E=100.0, L=1.0, c=1.0, sigma0=-100.0, b=100.0, t0=0.3, n_terms=None):
    """Exact axial displacement of the bar (METHOD.md), with ``u(0, t) = 0``.

    ``u = (c/E) sum_n (-1)^n [g(t - ((2n+1)L - x)/c) - g(t - ((2n+1)L + x)/c)]``, with
    ``g(tau) = H(tau) sigma0 sqrt(pi/(4b)) [erf(sqrt(b)(tau - t0)) + erf(sqrt(b) t0)]`` the
    time integral of ``f``; so ``E du/dx = sigma_xx``.

    Args:
        x1d: positions along the bar, any shape.
        t: times, broadcastable against ``x1d``.
        E: Young's modulus.
        L, c, sigma0, b, t0, n_terms: as in :func:`bar_stress_xx`.

    Returns:
        ``u_x`` with the broadcast shape of ``x1d`` and ``t``.
    """
    N = _bar_terms(t, L, c, n_terms, "bar_displacement_x")
    return _bar_displacement_series(x1d, t, E, L, c, sigma0, b, t0, N)


@functools.partial(jax.jit, static_argnames=("N",))
def _bar_displacement_series(x1d, t, E, L, c, sigma0, b, t0, N):
    sign, tau_m, tau_p = _series_args(x1d, t, N, L, c)
    sb = jnp.sqrt(b)
    amp = sigma0 * jnp.sqrt(jnp.pi / (4.0 * b))

    def g(tau):
        return jnp.where(tau > 0, amp * (erf(sb * (tau - t0)) + erf(sb * t0)), 0.0)

    return (c / E) * jnp.sum(sign * (g(tau_m) - g(tau_p)), axis=-1)


# --------------------------------------------------------------------------------------------
# Linear elasticity from a displacement field, by autodiff
# --------------------------------------------------------------------------------------------


def lame_parameters(E, nu, dim: int, plane: str = "strain"):
    """``(lam, mu)`` for dimension ``dim``; in 2D plane stress ``lam -> 2 lam mu/(lam + 2 mu)``.

    For ``dim == 1`` returns ``(None, None)`` (the 1D law is ``sigma = E u'``). ``plane`` only
    matters in 2D.
    """
    if plane not in ("strain", "stress"):
        raise ValueError(f"lame_parameters: plane={plane!r} must be 'strain' or 'stress'.")
    if dim == 1:
        return None, None
    if dim not in (2, 3):
        raise ValueError(f"lame_parameters: dim={dim!r} must be 1, 2 or 3.")
    lam = E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))
    mu = E / (2.0 * (1.0 + nu))
    if dim == 2 and plane == "stress":
        lam = 2.0 * lam * mu / (lam + 2.0 * mu)
    return lam, mu


def _point_fns(disp_fn, E, nu, plane):
    """Single-point ``u(p, t)`` and ``sigma(p, t)`` for ``p`` of shape ``[dim]``."""

    def u_pt(p, t):
        return disp_fn(p[None, :], t)[0]

    def sigma_pt(p, t):
        G = jax.jacfwd(u_pt)(p, t)  # G[i, j] = d u_i / d x_j
        dim = p.shape[0]
        if dim == 1:
            return E * G
        lam, mu = lame_parameters(E, nu, dim, plane)
        eps = 0.5 * (G + G.T)
        return lam * jnp.trace(eps) * jnp.eye(dim, dtype=G.dtype) + 2.0 * mu * eps

    return u_pt, sigma_pt


def _map_points(fn, x, t):
    x = _float(x)
    t = jnp.broadcast_to(jnp.asarray(t, dtype=x.dtype), x.shape[:-1])
    lead = x.shape[:-1]
    xf = x.reshape(-1, x.shape[-1])
    out = jax.vmap(fn)(xf, t.reshape(-1))
    return out.reshape(lead + out.shape[1:])


def stress_from_displacement(disp_fn, E, nu, plane="strain"):
    """Return ``sigma(x, t)``: the linear-elastic stress of a displacement field, by autodiff.

    Args:
        disp_fn: ``disp_fn(x, t) -> [n, dim]`` for ``x`` of shape ``[n, dim]`` and scalar ``t``
            (a static field may ignore ``t``).
        E: Young's modulus.
        nu: Poisson's ratio (unused in 1D, where ``sigma = E u'``).
        plane: ``"strain"`` or ``"stress"``; only used in 2D.

    Returns:
        A function ``sigma(x, t=0.0) -> [n, dim, dim]``.
    """
    lame_parameters(E, nu, 2, plane)  # validates plane
    _, sigma_pt = _point_fns(disp_fn, E, nu, plane)

    @jax.jit
    def sigma(x, t=0.0):
        return _map_points(sigma_pt, x, t)

    return sigma


def body_force_from_displacement(disp_fn, E, nu, rho, plane="strain"):
    """Return ``b(x, t) = rho s_tt - div sigma(s)``: the body force that makes ``s`` exact.

    Derivatives come from ``jax.jacfwd`` (in space and in time); works for dim 1, 2, 3
    (1D: ``sigma = E u'``; 2D: ``plane`` strain or stress; 3D: isotropic).

    Args:
        disp_fn: ``disp_fn(x, t) -> [n, dim]`` for ``x`` of shape ``[n, dim]`` and scalar ``t``.
        E: Young's modulus.
        nu: Poisson's ratio.
        rho: density (use 0 for statics).
        plane: ``"strain"`` or ``"stress"``; only used in 2D.

    Returns:
        A function ``b(x, t) -> [n, dim]``; ``t`` is a scalar or broadcasts against ``x[..., 0]``.
    """
    lame_parameters(E, nu, 2, plane)  # validates plane
    u_pt, sigma_pt = _point_fns(disp_fn, E, nu, plane)

    def b_pt(p, t):
        u_tt = jax.jacfwd(jax.jacfwd(u_pt, argnums=1), argnums=1)(p, t)
        dS = jax.jacfwd(sigma_pt)(p, t)  # dS[i, j, k] = d sigma_ij / d x_k
        return rho * u_tt - jnp.einsum("ijj->i", dS)

    @jax.jit
    def body_force(x, t):
        return _map_points(b_pt, x, t)

    return body_force


# --------------------------------------------------------------------------------------------
# Annulus (manufactured dynamic solution)
# --------------------------------------------------------------------------------------------


@jax.jit
def annulus_displacement(x, t):
    """``s = (sin(pi x/2) cos(pi y/2), cos(pi x/2) sin(pi y/2) / 2) sin(2 pi t)``.

    ``u_x`` is odd in x and even in y, ``u_y`` even in x and odd in y: the straight edges
    x = 0 and y = 0 are exact symmetry edges.

    Args:
        x: ``[n, 2]`` positions.
        t: time, scalar or broadcastable against ``x[..., 0]``.

    Returns:
        ``[n, 2]`` displacements.
    """
    x = _float(x)
    X, Y = 0.5 * jnp.pi * x[..., 0], 0.5 * jnp.pi * x[..., 1]
    w = jnp.sin(2.0 * jnp.pi * jnp.asarray(t, dtype=x.dtype))
    return jnp.stack([jnp.sin(X) * jnp.cos(Y) * w, 0.5 * jnp.cos(X) * jnp.sin(Y) * w], -1)


@jax.jit
def annulus_velocity(x, t):
    """Time derivative of :func:`annulus_displacement`, ``[n, 2]``."""
    x = _float(x)
    X, Y = 0.5 * jnp.pi * x[..., 0], 0.5 * jnp.pi * x[..., 1]
    w = 2.0 * jnp.pi * jnp.cos(2.0 * jnp.pi * jnp.asarray(t, dtype=x.dtype))
    return jnp.stack([jnp.sin(X) * jnp.cos(Y) * w, 0.5 * jnp.cos(X) * jnp.sin(Y) * w], -1)


@functools.lru_cache(maxsize=32)
def _annulus_fns(E, nu, rho, plane):
    return (
        stress_from_displacement(annulus_displacement, E, nu, plane),
        body_force_from_displacement(annulus_displacement, E, nu, rho, plane),
    )


def _annulus_cached(E, nu, rho, plane):
    try:
        return _annulus_fns(E, nu, rho, plane)  # compiled once per parameter set
    except TypeError:  # unhashable (e.g. traced) parameters: build afresh
        return _annulus_fns.__wrapped__(E, nu, rho, plane)


def annulus_stress(x, t, E=1.0, nu=0.25, plane="strain"):
    """Stress of the annulus field (autodiff of :func:`annulus_displacement`), ``[n, 2, 2]``."""
    return _annulus_cached(E, nu, 0.0, plane)[0](x, t)


def annulus_body_force(x, t, E=1.0, nu=0.25, rho=1.0, plane="strain"):
    """Body force ``rho s_tt - div sigma`` making :func:`annulus_displacement` exact, ``[n, 2]``.

    Derived by autodiff (:func:`body_force_from_displacement`); sinusoidal in time.
    """
    return _annulus_cached(E, nu, rho, plane)[1](x, t)


# --------------------------------------------------------------------------------------------
# rod_1d
# --------------------------------------------------------------------------------------------


@jax.jit
def rod_displacement(x):
    """Smooth exact field of the 1D statics problem: ``u = sin(2x) + exp(x)/2``.

    The problem is ``u'' = f`` on ``[0, 1]`` with ``f`` = :func:`rod_rhs`, ``u(0) = 1/2`` and
    ``u'(1) = 2 cos 2 + e/2`` (:func:`rod_strain` at 1).

    Args:
        x: ``[n, 1]`` positions.

    Returns:
        ``[n, 1]``.
    """
    x = _float(x)
    return jnp.sin(2.0 * x) + 0.5 * jnp.exp(x)


@jax.jit
def rod_strain(x):
    """``u'(x) = 2 cos(2x) + exp(x)/2``, ``[n, 1]``."""
    x = _float(x)
    return 2.0 * jnp.cos(2.0 * x) + 0.5 * jnp.exp(x)


@jax.jit
def rod_rhs(x):
    """``f = u''(x) = -4 sin(2x) + exp(x)/2``, ``[n, 1]`` (the problem is ``u'' = f``)."""
    x = _float(x)
    return -4.0 * jnp.sin(2.0 * x) + 0.5 * jnp.exp(x)


def rod_frequencies(n_modes, L=1.0, c=1.0):
    """Angular frequencies of a fixed-free rod: ``omega_n = (2n - 1) pi c / (2 L)``, n = 1..n_modes.

    Returns:
        ``[n_modes]``.
    """
    k = jnp.arange(1, int(n_modes) + 1, dtype=jnp.result_type(float))
    return (2.0 * k - 1.0) * jnp.pi * c / (2.0 * L)
