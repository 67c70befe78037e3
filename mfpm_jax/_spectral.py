"""Spectra of the condensed operator K~/rho: explicit-step limit and growing modes (host-only).

The semi-discrete system is ``s'' = A s`` with ``A = K~ / rho``. An eigenvalue lambda gives
modes ``exp(+-sqrt(lambda) t)``: the physical ones have lambda on the negative real axis
(``sqrt(lambda) = i omega``). MFPM collocation makes A non-symmetric, so eigenvalues can leave
that axis, and a mode grows at the rate ``|Re sqrt(lambda)|`` whatever dt is. The
central-difference scheme needs ``dt <= 2 / omega_max`` with ``omega_max^2 = max |lambda|``.

With a stabilisation (velocity damping ``s'' = A s - C s'``, ``_stabilize.py``) the growth rate
is the largest real part of the eigenvalues mu of the first-order system
``[[0, I], [A, -C]]``: for Caughey / Rayleigh damping (``C = beta (-A)^p``) exactly
``mu^2 + c mu - lambda = 0`` per eigenvalue of A, with ``c = beta (-lambda)^p``; for
hyperviscosity a dense eigensolve of the ``2 nI`` system (ARPACK's right-most ones beyond).

Every explicit-step figure (:func:`critical_dt`, ``Spectrum.critical_dt``) comes from one
cached ``omega_max`` per material (:func:`omega_max`), so the two always agree, and every
ARPACK call uses the one setting of :func:`_arpack`.

:func:`growth_estimate` is the cheap check that simulate runs before a run when no spectrum
is cached: a fixed number of Arnoldi steps on ``K~ / rho``, whose Ritz values map exactly to
the first-order eigenvalues of the plain, Rayleigh and Caughey schemes (the damping commutes
with A). A right-most ARPACK search on the damped first-order system itself does not converge
in a few hundred matvecs (its right-most eigenvalues sit in the dense cluster of weakly damped
physical modes near the imaginary axis), and its unconverged Ritz values leave the spectrum
on both sides, so that system is not what the estimate iterates on.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import logging
import math

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse.linalg as spla

from ._checks import eager, is_traced
from ._condense import blocks, condensed_apply, condensed_arrays
from ._lru import kept
from ._solve import as_discretization, resolve
from ._stabilize import (
    DEFAULT_STABILIZATION,
    as_stabilization,
    caughey_rate,
    damped_critical_dt,
    laplacian_damping,
    resolve_stabilization,
)

__all__ = [
    "Spectrum",
    "GrowthEstimate",
    "spectrum",
    "critical_dt",
    "omega_max",
    "dense_condensed",
    "growth_estimate",
]

# Debug records of the host-side eigen-work (logger "mfpm_jax"), for users who ask why a
# call took time; the tests count the growth estimates through them.
_log = logging.getLogger(__name__)

# ARPACK for the spectra's extremes: relative tolerance and Arnoldi vectors (at least
# 2 k + 1). On the 2D bar at N = 1e4 tol 1e-6 with 20 vectors gives max |lambda| to ~1e-9
# relative of a tol 1e-10 / 40-vector reference (benchmarks/README.md, "Spectra").
ARPACK_TOL = 1e-6
ARPACK_NCV = 20
ARPACK_MAXITER = 3000  # restarts; ARPACK_NCV matvecs each
# The largest magnitude alone (omega_max, the damping's largest rate): asking for one
# eigenvalue stalls where the top of the spectrum is a tight cluster (a user's 100 x 100
# square: no convergence in 3000 restarts), while asking for the top 6 with 40 vectors
# converges in a few hundred matvecs and gives the largest to ~1e-13 at a loose tolerance
# (benchmarks/README.md, "Spectra"). Each attempt is capped; the second widens the basis.
MAGNITUDE_ATTEMPTS = ((6, 40), (12, 80))  # (eigenvalues asked for, Arnoldi vectors)
MAGNITUDE_TOL = 1e-4
MAGNITUDE_MAXITER = 300
DENSE_OMEGA_MAX = 64  # up to this many interior dofs omega_max comes from a dense eigensolve
# The cheap growth estimate of simulate's pre-run check (:func:`growth_estimate`): Arnoldi
# steps (one matvec each, no restart), and the largest interior-dof count it runs at (its
# Krylov basis holds (GROWTH_STEPS + 1) x nI floats and its Gram-Schmidt work grows like
# GROWTH_STEPS^2 nI). Chosen by measurement (benchmarks/README.md, "Stable defaults").
GROWTH_STEPS = 80
GROWTH_MAX_DOFS = 200_000


def _material_key(material):
    return (float(material.E), float(material.nu), float(material.rho), material.plane)


def _concrete(material, func):
    if is_traced((material.E, material.nu, material.rho)):
        raise ValueError(
            f"{func} is host-only: pass concrete material values (E, nu, rho), not JAX tracers."
        )


@functools.lru_cache(maxsize=8)
def _apply_kernel(structure):
    """One jitted ``(arrays, rho, s_I) -> K~ s_I / rho`` per structure, shared by every
    material and caller (omega_max's ARPACK, the growth estimate), so it compiles once."""
    nB = len(blocks(structure).B)

    @jax.jit
    def apply(arr, rho, s_I):
        boundary, force = condensed_apply(structure, arr, blocked=True)
        return force(s_I, boundary(s_I, jnp.zeros((nB,), s_I.dtype))) / rho

    return apply


def condensed_matvec(disc, material):
    """Jitted ``s_I -> K~ s_I / rho`` (homogeneous boundary data)."""
    lam, mu = material.lame(disc.dim)
    arr = condensed_arrays(disc.structure, disc.d2, disc.d1, lam, mu)
    rho = jnp.asarray(material.rho, disc.points.dtype)
    kernel = _apply_kernel(disc.structure)
    return lambda s_I: kernel(arr, rho, s_I)


def _full(disc, bl, s_I, s_B):
    u = jnp.zeros((disc.n * disc.dim,), s_I.dtype).at[bl.I].set(s_I).at[bl.B].set(s_B)
    return u.reshape(disc.n, disc.dim)


def damping_matvec(disc, material, res):
    """``v_I -> C v_I``: the homogeneous damping operator on interior velocities (JAX).

    Boundary velocities follow from the boundary rows with g = 0, as in the stepping.
    """
    lam, mu = material.lame(disc.dim)
    arr = condensed_arrays(disc.structure, disc.d2, disc.d1, lam, mu)
    boundary, force = condensed_apply(disc.structure, arr, blocked=True)  # ARPACK's matvec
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


def dense_condensed(problem_or_disc, material=None) -> np.ndarray:
    """The dense condensed operator ``K~ / rho`` on interior dofs (small problems only).

    Built column by column from the matrix-free operator, for spectra and tests.
    """
    disc = as_discretization(problem_or_disc)
    material, _, _ = resolve(disc, material, None, None)
    nI = len(blocks(disc.structure).I)
    if nI > 20000:
        raise ValueError(f"dense_condensed: {nI} interior dofs is too many for a dense matrix.")
    op = condensed_matvec(disc, material)
    cols = jax.vmap(op, in_axes=1, out_axes=1)(jnp.eye(nI, dtype=disc.points.dtype))
    return np.asarray(cols)


# Spectral results by (structure, positions), least recently used dropped beyond
# _SHARED_KEPT: a discretisation built again from the same cloud (a notebook cell run again)
# finds the ARPACK results of the one before instead of paying them again. The dense
# condensed matrices, large, live and die with their own discretisation.
_SHARED: collections.OrderedDict = collections.OrderedDict()
_SHARED_KEPT = 8


def _results(disc, name: str) -> dict:
    """The cache of ``name`` results (keyed by material and scheme) for ``disc``'s operator."""
    if is_traced(disc.points):
        return disc._cache.setdefault(name, {})
    return kept(_SHARED, (disc.structure, disc.points_digest), dict, _SHARED_KEPT).setdefault(
        name, {}
    )


def _dense(disc, material):
    cache = disc._cache.setdefault("dense_condensed", {})
    key = _material_key(material)
    if key not in cache:
        cache[key] = dense_condensed(disc, material)
    return cache[key]


def _arpack(matvec, n, k, which, v0, partial=False, *, tol=ARPACK_TOL, ncv=None, maxiter=None):
    """``k`` eigenvalues of an ``n x n`` matrix-free operator (``which``: ARPACK's "LM", "LR").

    ``partial=True`` returns the converged ones when ARPACK stops short (they bound the
    extreme values from inside) instead of raising. ``ncv`` defaults to
    ``max(2 k + 1, ARPACK_NCV)`` and is capped at ``n - 1``; ``maxiter`` (restarts) defaults
    to ``ARPACK_MAXITER``.
    """
    A = spla.LinearOperator((n, n), matvec=matvec, dtype=np.float64)
    ncv = min(n - 1, max(2 * k + 1, ARPACK_NCV) if ncv is None else ncv)
    try:
        return spla.eigs(
            A,
            k=k,
            which=which,
            v0=v0,
            tol=tol,
            ncv=ncv,
            maxiter=ARPACK_MAXITER if maxiter is None else maxiter,
            return_eigenvectors=False,
        )
    except spla.ArpackNoConvergence as err:
        if partial:
            return err.eigenvalues
        raise


def _largest_magnitude(matvec, n, v0, what):
    """``max |lambda|`` of an ``n x n`` matrix-free operator (``MAGNITUDE_ATTEMPTS``)."""
    for k, ncv in MAGNITUDE_ATTEMPTS:
        try:
            lam = _arpack(
                matvec,
                n,
                min(k, n - 2),
                "LM",
                v0,
                tol=MAGNITUDE_TOL,
                ncv=ncv,
                maxiter=MAGNITUDE_MAXITER,
            )
        except spla.ArpackNoConvergence:
            continue
        return float(np.max(np.abs(lam)))
    raise RuntimeError(
        f"{what}: ARPACK found no largest-magnitude eigenvalue of the {n}-dof condensed "
        f"operator in {len(MAGNITUDE_ATTEMPTS)} capped attempts, so the explicit step cannot "
        f"be sized. Nearly coincident particles give a huge, clustered top of the spectrum: "
        f"check the cloud, and mf.stability.spectrum on a coarser version of it."
    )


def _host(op):
    return lambda v: np.asarray(op(jnp.asarray(v)))


def omega_max(problem_or_disc, material=None) -> float:
    """``sqrt(max |lambda|)`` of ``K~ / rho`` (host-only, cached per material).

    A dense eigensolve up to ``DENSE_OMEGA_MAX`` interior dofs, ARPACK (the top few by
    magnitude, ``MAGNITUDE_ATTEMPTS``) on the matrix-free operator beyond.
    :func:`critical_dt` and :func:`spectrum` both read it.
    """
    disc = as_discretization(problem_or_disc)
    material, _, _ = resolve(disc, material, None, None)
    _concrete(material, "omega_max")
    cache = _results(disc, "omega_max")
    key = _material_key(material)
    if key not in cache:
        # under an outer jit (e.g. jax.jit(jax.grad(loss)) around simulate) the concrete
        # set-up must run eagerly, not be staged into the caller's trace
        with eager():
            nI = len(blocks(disc.structure).I)
            if nI <= DENSE_OMEGA_MAX:  # ARPACK needs ncv < nI; a dense eigensolve is instant
                lam = np.linalg.eigvals(_dense(disc, material))
            else:
                v0 = np.random.default_rng(0).standard_normal(nI)
                lam = _largest_magnitude(
                    _host(condensed_matvec(disc, material)), nI, v0, "omega_max"
                )
            cache[key] = math.sqrt(float(np.max(np.abs(lam))))
    return cache[key]


def _damping_max(disc, material, res, omega):
    """Largest damping rate ``c_d`` of the resolved scheme (for the explicit-step limit)."""
    if res.kind in ("rayleigh", "caughey"):
        return res.beta * omega ** (2 * res.p)  # exact per mode: C = beta (-A)^p
    if res.kind == "none":
        return 0.0
    cache = _results(disc, "damping_max")
    key = _material_key(material) + res.key
    if key not in cache:
        with eager():
            nI = len(blocks(disc.structure).I)
            v0 = np.random.default_rng(0).standard_normal(nI)
            C = damping_matvec(disc, material, res)
            cache[key] = _largest_magnitude(_host(C), nI, v0, "critical_dt (damping rate)")
    return cache[key]


def critical_dt(problem_or_disc, material=None, stabilization=DEFAULT_STABILIZATION) -> float:
    """The explicit-step limit of :func:`mfpm_jax.simulate` with the same ``stabilization``
    (host-only).

    Undamped (``stabilization=None``) it is ``2 / omega_max``, where ``omega_max^2`` is the
    largest eigenvalue magnitude of the condensed operator ``K~ / rho`` (:func:`omega_max`:
    ARPACK on a matrix-free operator, no dense eigensolve, no K~). With a stabilisation
    (velocity damping of largest rate ``c_d``, lagged half a step) the limit is the root of
    ``omega_max^2 dt^2 + 2 c_d dt = 4``: for Caughey / Rayleigh damping
    ``c_d = beta omega_max^(2p)`` (exact per mode); for hyperviscosity ``c_d`` is the largest
    eigenvalue magnitude of the damping operator (ARPACK), a conservative combination. The
    default is simulate's default (``"caughey"``, about 0.45-0.7 of ``2 / omega_max``), so
    ``simulate(disc, t, dt=c * critical_dt(disc))`` is accepted for every ``c <= 1``, and
    ``mf.stability.spectrum(disc).critical_dt`` is the same number.
    """
    disc = as_discretization(problem_or_disc)
    material, _, _ = resolve(disc, material, None, None)
    _concrete(material, "critical_dt")
    omega = omega_max(disc, material)
    res = resolve_stabilization(disc, material, stabilization)
    return damped_critical_dt(omega, _damping_max(disc, material, res, omega))


@dataclasses.dataclass(frozen=True)
class Spectrum:
    """Eigen-information of ``K~ / rho``, with or without damping.

    Attributes:
        eigenvalues: ``[m]`` complex: all (dense) or the extreme ones (ARPACK).
        omega_max: largest angular frequency ``sqrt(max |lambda|)`` (:func:`omega_max`).
        critical_dt: the explicit-step limit of the scheme, ``critical_dt(disc, material,
            stabilization)`` (``2 / omega_max`` undamped).
        growth_rate: undamped ``max |Re sqrt(lambda)|``, damped ``max(0, max Re mu)``, in
            1/time; 0 means no growing mode.
        growth_per_transit: ``growth_rate * L / c`` (e-folds per wave transit of the cloud).
        n_off_axis: eigenvalues off the negative real axis (relative tolerance 1e-8).
        dense: whether every eigenvalue was computed (otherwise the largest-magnitude ones
            and the squares of the first-order system's right-most eigenvalues).
        stabilization: the damping kind (``"none"``, ``"rayleigh"``, ``"caughey"``,
            ``"hyperviscosity"``).
        first_order: ``[m']`` eigenvalues mu of the (damped) first-order system; without
            damping ``+-sqrt(lambda)``.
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


def _eigenvalues(disc, material, dense_max, n_extreme):
    """Eigenvalues of A (all, or the extreme ones), cached per material."""
    nI = len(blocks(disc.structure).I)
    ecache = _results(disc, "eigenvalues")
    ekey = _material_key(material) + (nI <= dense_max, n_extreme)
    if ekey not in ecache:
        if nI <= dense_max:
            ecache[ekey] = (np.linalg.eigvals(_dense(disc, material)), True)
        else:
            op = _host(condensed_matvec(disc, material))
            v0 = np.random.default_rng(0).standard_normal(nI)
            lam = _arpack(op, nI, min(n_extreme, nI - 2), "LM", v0, partial=True)
            # Growth rates are the real parts of the first-order system's eigenvalues
            # +-sqrt(lambda): ask ARPACK for the right-most ones of [[0, I], [A, 0]]. This may
            # not converge in full; the converged ones are kept, so growth_rate is then a
            # lower bound.
            F = lambda w: np.concatenate([w[nI:], op(w[:nI])])  # noqa: E731
            mu = _arpack(
                F, 2 * nI, min(n_extreme, 2 * nI - 2), "LR", np.concatenate([v0, v0]), partial=True
            )
            ecache[ekey] = (np.concatenate([lam, mu**2]), False)
    return ecache[ekey]


def spectrum(
    problem_or_disc,
    material=None,
    *,
    dense_max: int = 4000,
    n_extreme: int = 12,
    stabilization=DEFAULT_STABILIZATION,
) -> Spectrum:
    """Eigenvalues of the condensed operator (host-only) for the scheme ``simulate`` runs.

    Args:
        problem_or_disc: a problem or discretisation.
        material: overrides the problem's material (concrete values).
        stabilization: the ``stabilization`` given to :func:`mfpm_jax.simulate`; the default
            is simulate's (``"caughey"``), so ``spectrum(p).critical_dt == critical_dt(p)``.
            None / ``"none"`` gives the plain operator's growth. growth_rate and critical_dt
            are those of the damped scheme (a hyperviscous first-order system of
            ``2 nI <= dense_max`` unknowns is solved densely).
        dense_max: up to this many interior dofs, ``numpy.linalg.eigvals`` of the dense
            condensed matrix; beyond, ARPACK on the matrix-free operator for the
            ``n_extreme`` eigenvalues of largest magnitude and of the first-order system's
            largest real part.

    Returns:
        :class:`Spectrum`.
    """
    disc = as_discretization(problem_or_disc)
    material, _, _ = resolve(disc, material, None, None)
    _concrete(material, "spectrum")
    with eager():
        lam, dense = _eigenvalues(disc, material, dense_max, n_extreme)
        mag = np.abs(lam)
        root = np.sqrt(lam.astype(complex))
        growth = float(np.max(np.abs(root.real)))
        tol = 1e-8 * mag.max()
        off = int(np.sum((np.abs(lam.imag) > tol) | (lam.real > tol)))
        L = float(np.max(np.ptp(np.asarray(disc.points), axis=0)))
        c = float(material.wave_speed(disc.dim))
        res = resolve_stabilization(disc, material, as_stabilization(stabilization))
        first, decay = np.concatenate([root, -root]), 0.0
        if res.kind != "none":
            first = _damped_first_order(disc, material, res, lam, dense_max, n_extreme)
            top = float(np.max(first.real))
            growth, decay = max(top, 0.0), max(-top, 0.0)
        crit = critical_dt(disc, material, stabilization)
    spec = Spectrum(
        lam,
        omega_max(disc, material),
        crit,
        growth,
        growth * L / c,
        off,
        dense,
        res.kind,
        first,
        decay,
    )
    # simulate() reads this to warn about runs that the spectrum says will grow
    _results(disc, "spectrum")[_material_key(material) + res.key] = spec
    return spec


def cached_spectrum(disc, material, res):
    """The spectrum last computed for this material and resolved stabilisation, or None."""
    return _results(disc, "spectrum").get(_material_key(material) + res.key)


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
    if 2 * nI <= dense_max:
        A = _dense(disc, material)
        Cd = np.asarray(jax.vmap(C, in_axes=1, out_axes=1)(jnp.eye(nI, dtype=disc.points.dtype)))
        M = np.block([[np.zeros((nI, nI)), np.eye(nI)], [A, -Cd]])
        return np.linalg.eigvals(M)
    op, Ch = _host(condensed_matvec(disc, material)), _host(C)
    F = lambda w: np.concatenate([w[nI:], op(w[:nI]) - Ch(w[nI:])])  # noqa: E731
    v0 = np.random.default_rng(0).standard_normal(2 * nI)
    return _arpack(F, 2 * nI, min(n_extreme, 2 * nI - 2), "LR", v0, partial=True)


@dataclasses.dataclass(frozen=True)
class GrowthEstimate:
    """A cheap estimate of a scheme's growth rate (:func:`growth_estimate`).

    Attributes:
        growth_rate: ``max(0, max Re mu)`` over the first-order eigenvalues mu that the Ritz
            values of ``K~ / rho`` give; in 1/time. The Ritz values of a short Arnoldi run
            approach the extreme eigenvalues from inside, so in practice this is at most the
            true rate (benchmarks/README.md, "Stable defaults": up to 0.2 % above it).
        n_matvecs: applications of ``K~ / rho`` it took (at most ``GROWTH_STEPS``).
        ritz: ``[m]`` complex Ritz values of ``K~ / rho``.
        stabilization: the damping kind it was computed for.
    """

    growth_rate: float
    n_matvecs: int
    ritz: np.ndarray = dataclasses.field(repr=False)
    stabilization: str = "none"


def _first_order_growth(res, lam):
    """``max Re mu`` of the first-order eigenvalues of each lambda of A under the commuting
    damping ``C = beta (-A)^p`` (plain: ``mu = +-sqrt(lambda)``)."""
    lam = np.asarray(lam, complex)
    if res.kind == "none":
        return float(np.max(np.abs(np.sqrt(lam).real)))
    c = caughey_rate(res, lam)
    s = np.sqrt(c * c + 4 * lam)
    return float(np.max(np.maximum((-c + s).real, (-c - s).real) / 2))


def _ritz_values(matvec, n, steps, seed=0):
    """Ritz values of ``steps`` Arnoldi steps from a random start (classical Gram-Schmidt
    applied twice, no restart); stops early on an invariant subspace, whose Ritz values are
    eigenvalues. Returns ``(ritz, matvecs)``."""
    m = min(int(steps), n)
    V = np.empty((m + 1, n))
    H = np.zeros((m + 1, m))
    v = np.random.default_rng(seed).standard_normal(n)
    V[0] = v / np.linalg.norm(v)
    for j in range(m):
        w = np.array(matvec(V[j]), dtype=np.float64)
        for _ in range(2):
            h = V[: j + 1] @ w
            w -= h @ V[: j + 1]
            H[: j + 1, j] += h
        H[j + 1, j] = norm = float(np.linalg.norm(w))
        if norm <= 1e-12 * np.abs(H[: j + 1, : j + 1]).max():
            m = j + 1
            break
        V[j + 1] = w / norm
    return np.linalg.eigvals(H[:m, :m]), m


def growth_estimate(disc, material, res):
    """Cheap growth rate of the scheme ``s'' = A s - C s'`` that simulate runs, or None.

    ``GROWTH_STEPS`` Arnoldi steps on ``A = K~ / rho`` (one matvec each, the jitted kernel
    omega_max compiled, no shift-invert, no restart). For the plain scheme and for Caughey /
    Rayleigh damping, ``C = beta (-A)^p`` commutes with A, so each eigenpair of A gives the
    first-order eigenvalues mu exactly (``mu^2 + c mu - lambda = 0``, ``c = beta
    (-lambda)^p``), and the estimate maps the Ritz values through that equation. The modes
    that amplify a run by e^10 are far off the negative real axis, where the Ritz values
    converge first; slower growth can be missed (the rate is in practice a lower bound).

    The Ritz values are cached per (nu, plane) and scaled by E / rho, so that a sweep over E
    and rho pays one Arnoldi run. Returns None (no estimate) for hyperviscosity, whose
    damping does not commute with A (the Ritz values of its first-order system need many
    more steps to be trusted), and above ``GROWTH_MAX_DOFS`` interior dofs. Host-only and
    concrete: the caller skips it under a trace. Cached where :func:`spectrum` caches, so a
    later :func:`cached_spectrum` finds it; a full spectrum, once computed, replaces it.
    """
    key = _material_key(material) + res.key
    cache = _results(disc, "spectrum")
    if key in cache:
        return cache[key]
    nI = len(blocks(disc.structure).I)
    if res.kind not in ("none", "rayleigh", "caughey") or nI > GROWTH_MAX_DOFS:
        return None
    # K~ is homogeneous of degree 1 in (lambda, mu), i.e. in E at fixed nu (value rows, which
    # do not scale, cancel in K_BB^-1 K_BI), so A's Ritz values scale with E / rho: one Arnoldi
    # run serves every E and rho of a nu, and a sweep over them pays it once.
    unit = _results(disc, "growth_ritz")
    ukey = (float(material.nu), material.plane)
    scale = float(material.E) / float(material.rho)
    if ukey not in unit:
        if nI <= DENSE_OMEGA_MAX:  # Arnoldi would span everything: the dense eigenvalues
            ritz, n_mv = np.linalg.eigvals(_dense(disc, material)), nI
        else:
            op = _host(condensed_matvec(disc, material))
            ritz, n_mv = _ritz_values(op, nI, GROWTH_STEPS)
            _log.debug("growth estimate: %d Arnoldi steps on %d interior dofs", n_mv, nI)
        unit[ukey] = (ritz / scale, n_mv)
    ritz, n_mv = unit[ukey]
    ritz = ritz * scale
    est = GrowthEstimate(max(_first_order_growth(res, ritz), 0.0), n_mv, ritz, res.kind)
    cache[key] = est
    return est
