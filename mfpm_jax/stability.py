"""Spectrum of the condensed operator K~/rho: explicit-step limit and growing modes.

The semi-discrete system is ``s'' = A s`` with ``A = K~ / rho``. An eigenvalue lambda gives
modes ``exp(+-sqrt(lambda) t)``: the physical ones have lambda on the negative real axis
(``sqrt(lambda) = i omega``). MFPM collocation makes A non-symmetric, so eigenvalues can leave
that axis, and a mode grows at the rate ``|Re sqrt(lambda)|`` whatever dt is. The
central-difference scheme needs ``dt <= 2 / omega_max`` with ``omega_max^2 = max |lambda|``.

With a stabilisation (velocity damping ``s'' = A s - C s'``, ``_stabilize.py``) the growth rate
is the largest real part of the eigenvalues mu of the first-order system
``[[0, I], [A, -C]]``: for Rayleigh damping (``C = -beta A``) exactly
``mu = (beta lambda +- sqrt(beta^2 lambda^2 + 4 lambda)) / 2`` per eigenvalue of A; for
hyperviscosity a dense eigensolve of the ``2 nI`` system (ARPACK's right-most ones beyond).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse.linalg as spla

from ._condense import blocks
from ._dynamics import _condensed_matvec, critical_dt, damping_matvec, dense_condensed
from ._solve import as_discretization, resolve
from ._stabilize import as_stabilization, caughey_rate, damped_critical_dt, resolve_stabilization

__all__ = ["Spectrum", "spectrum"]


@dataclasses.dataclass(frozen=True)
class Spectrum:
    """Eigen-information of ``K~ / rho``.

    Attributes:
        eigenvalues: ``[m]`` complex: all (dense) or the extreme ones (ARPACK).
        omega_max: largest angular frequency ``sqrt(max |lambda|)``.
        critical_dt: ``2 / omega_max``.
        growth_rate: ``max |Re sqrt(lambda)|`` in 1/time; 0 means no growing mode.
        growth_per_transit: ``growth_rate * L / c`` (e-folds per wave transit of the cloud).
        n_off_axis: eigenvalues off the negative real axis (relative tolerance 1e-8).
        dense: whether every eigenvalue was computed (otherwise the largest-magnitude ones
            and the squares of the first-order system's right-most eigenvalues).
        stabilization: the damping kind (``"none"``, ``"rayleigh"``, ``"hyperviscosity"``).
        first_order: ``[m']`` eigenvalues mu of the (damped) first-order system; without
            damping ``+-sqrt(lambda)``. ``growth_rate = max(0, max Re mu)``.
        decay_rate: ``-max Re mu`` when it is positive (the slowest decay of a damped
            system; 0 without damping).
    """

    eigenvalues: np.ndarray
    omega_max: float
    critical_dt: float
    growth_rate: float
    growth_per_transit: float
    n_off_axis: int
    dense: bool
    stabilization: str = "none"
    first_order: np.ndarray | None = None
    decay_rate: float = 0.0


def spectrum(problem_or_disc, material=None, *, dense_max: int = 4000, n_extreme: int = 12,
             stabilization=None):
    """Eigenvalues of the condensed operator (host-only), with or without damping.

    Args:
        problem_or_disc: a problem or discretisation.
        material: overrides the problem's material (concrete values).
        stabilization: None or the ``stabilization`` given to :func:`mfpm_jax.simulate`;
            growth_rate and critical_dt are then those of the damped scheme (a hyperviscous
            first-order system of ``2 nI <= dense_max`` unknowns is solved densely).
        dense_max: up to this many interior dofs, ``numpy.linalg.eigvals`` of the dense
            condensed matrix; beyond, ARPACK on the matrix-free operator for the
            ``n_extreme`` eigenvalues of largest magnitude, largest real part and largest
            imaginary part.

    Returns:
        :class:`Spectrum`.
    """
    disc = as_discretization(problem_or_disc)
    material, _, _ = resolve(disc, material, None, None)
    nI = len(blocks(disc.structure).I)
    mkey = (float(material.E), float(material.nu), float(material.rho), material.plane)
    # The plain eigenvalues are cached per material, so that asking for the same spectrum with
    # another stabilisation costs only the damped part.
    ecache = disc._cache.setdefault("eigenvalues", {})
    ekey = mkey + (nI <= dense_max, n_extreme)
    if ekey in ecache:
        lam, dense = ecache[ekey]
    elif nI <= dense_max:
        lam = np.linalg.eigvals(_dense(disc, material))
        dense = True
    else:
        op = _condensed_matvec(disc, material)
        A = spla.LinearOperator((nI, nI), matvec=lambda v: np.asarray(op(jnp.asarray(v))),
                           dtype=np.float64)
        v0 = np.random.default_rng(0).standard_normal(nI)
        lam = _eigs(A, min(n_extreme, nI - 2), "LM", v0)
        # Growth rates are the real parts of the first-order system's eigenvalues
        # +-sqrt(lambda): ask ARPACK for the right-most ones of [[0, I], [A, 0]]. This may not
        # converge in full; the converged ones are kept, so growth_rate is then a lower bound.
        F = spla.LinearOperator((2 * nI, 2 * nI), dtype=np.float64, matvec=lambda w: np.concatenate(
            [w[nI:], A.matvec(w[:nI])]))  # fmt: skip
        mu = _eigs(F, min(n_extreme, 2 * nI - 2), "LR", np.concatenate([v0, v0]))
        lam = np.concatenate([lam, mu**2])
        dense = False
    ecache[ekey] = (lam, dense)
    mag = np.abs(lam)
    omega_max = float(np.sqrt(mag.max()))
    root = np.sqrt(lam.astype(complex))
    growth = float(np.max(np.abs(root.real)))
    tol = 1e-8 * mag.max()
    off = int(np.sum((np.abs(lam.imag) > tol) | (lam.real > tol)))
    x = np.asarray(disc.points)
    L = float(np.max(np.ptp(x, axis=0)))
    c = float(material.wave_speed(disc.dim))
    res = resolve_stabilization(disc, material, as_stabilization(stabilization))
    crit = 2.0 / omega_max
    first, decay = np.concatenate([root, -root]), 0.0
    if res.kind != "none":
        first = _damped_first_order(disc, material, res, lam, dense_max, n_extreme)
        top = float(np.max(first.real))
        growth, decay = max(top, 0.0), max(-top, 0.0)
        # the damped explicit limit (exact per mode for Rayleigh; see critical_dt)
        if res.kind in ("rayleigh", "caughey"):
            crit = damped_critical_dt(omega_max, res.beta * omega_max ** (2 * res.p))
        else:
            crit = critical_dt(disc, material, stabilization)
    spec = Spectrum(lam, omega_max, crit, growth, growth * L / c, off, dense, res.kind, first,
                    decay)  # fmt: skip
    # simulate() reads this to warn about runs that the spectrum says will grow
    key = (float(material.E), float(material.nu), float(material.rho), material.plane) + res.key
    disc._cache.setdefault("spectrum", {})[key] = spec
    return spec


def _damped_first_order(disc, material, res, lam, dense_max, n_extreme):
    """Eigenvalues mu of ``[[0, I], [A, -C]]`` for the resolved damping."""
    if res.kind in ("rayleigh", "caughey"):
        # C = beta (-A)^p commutes with A: mu^2 + c mu - lambda = 0 for each lambda, with
        # c = beta (-lambda)^p (Rayleigh, p = 1: c = -beta lambda)
        lam = lam.astype(complex)
        c = caughey_rate(res, lam)
        s = np.sqrt(c * c + 4 * lam)
        return np.concatenate([(-c + s) / 2, (-c - s) / 2])
    nI = len(blocks(disc.structure).I)
    C = damping_matvec(disc, material, res)
    op = _condensed_matvec(disc, material)
    if 2 * nI <= dense_max:
        A = _dense(disc, material)
        Cd = np.asarray(jax.vmap(C, in_axes=1, out_axes=1)(jnp.eye(nI, dtype=disc.points.dtype)))
        M = np.block([[np.zeros((nI, nI)), np.eye(nI)], [A, -Cd]])
        return np.linalg.eigvals(M)
    F = spla.LinearOperator((2 * nI, 2 * nI), dtype=np.float64, matvec=lambda w: np.concatenate(
        [w[nI:], np.asarray(op(jnp.asarray(w[:nI]))) - np.asarray(C(jnp.asarray(w[nI:])))]))
    v0 = np.random.default_rng(0).standard_normal(2 * nI)
    return _eigs(F, min(n_extreme, 2 * nI - 2), "LR", v0)


def _dense(disc, material):
    key = (float(material.E), float(material.nu), float(material.rho), material.plane)
    cache = disc._cache.setdefault("dense_condensed", {})
    if key not in cache:
        cache[key] = dense_condensed(disc, material)
    return cache[key]


def _eigs(A, k, which, v0, maxiter=3000):
    try:
        return spla.eigs(A, k=k, which=which, v0=v0, tol=1e-8, maxiter=maxiter,
                         return_eigenvectors=False)  # fmt: skip
    except spla.ArpackNoConvergence as err:
        return err.eigenvalues
