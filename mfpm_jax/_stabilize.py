"""Stabilisation of the explicit dynamics: velocity damping that removes growing modes.

MFPM collocation makes the condensed operator ``A = K~ / rho`` non-symmetric; eigenvalues
``lambda = -omega^2 (1 - i eps)`` off the negative real axis give modes that grow at
``Re sqrt(lambda) ~ omega eps / 2`` whatever dt is (``stability.py``). A damping term
``s'' = A s - C s'`` moves the first-order eigenvalues ``mu`` (of ``[[0, I], [A, -C]]``) left.
Three choices of C are offered (all use the leapfrog's half-step velocity
``v^{n-1/2} = (s^n - s^{n-1}) / dt``, boundary values included, so the scheme stays explicit):

* ``"rayleigh"``: stiffness-proportional damping ``C = -beta A`` with ``beta = alpha h / c``
  (``h`` the mean neighbour distance, ``c`` the P-wave speed). C commutes with A, so each mode
  is damped exactly: ``mu^2 - beta lambda mu - lambda = 0``, a mode of frequency omega decays at
  ``beta omega^2 / 2`` and a growing one is removed once ``beta >= 2 Re sqrt(lambda)/|lambda|``.
  Cost per step: none beyond two vector updates, since ``K~ s + beta K~ v = K~ (s + beta v)``
  (one force evaluation on ``s + beta v``, boundary values included). The damping is O(h) in
  the equations, so it costs accuracy at first order in h (see benchmarks/README.md).
* ``"caughey"`` (the default of :func:`mfpm_jax.simulate`): the Caughey series member
  ``C = beta (-A)^p`` with ``beta = alpha (h / c)^(2p - 1)``; p = 1 is Rayleigh. It commutes
  with A, so each mode is damped exactly, at ``c(lambda) = beta (-lambda)^p``: about
  ``alpha (h omega / c)^(2p) c / h``, i.e. strongly at the grid scale, where MFPM's growing modes
  sit (omega ~ 0.8 omega_max), and at ``O(h^(2p-1))`` for a resolved mode. With p = 2 the
  damping is an O(h^3) term, so second order is kept. The stepping applies A to the half-step
  velocity with its true boundary values (``w = A v``), then once more with homogeneous
  boundary data for w; the second application errs only in the first interior layer, by
  ``O(alpha h)`` there, which acts like an O(h^2) surface load. Cost per step: one extra force
  evaluation and one extra boundary solve for p = 2 (the last application shares the force
  evaluation with the step: with ``w = -A v``, ``A s - C v = A (s + beta w)``).
* ``"hyperviscosity"``: ``-C v = (-1)^(p+1) gamma h_i^(2p) (Delta_h^p v)_i`` with the MFPM
  Laplacian weights on the whole cloud and ``gamma = alpha c / h`` (as RBF-FD codes do). Its
  consistency error is O(h^(2p-1)); its largest damping rate (~ 64 gamma for p = 2) shortens the
  explicit step. Cost per step: p Laplacian gathers over every particle.

No damping removes a positive *real* eigenvalue of A (a static instability, ``mu^2 + c mu =
lambda > 0`` always has a positive root): those come from degenerate stencils (k = 9 on
jittered layouts) and need more neighbours (k >= 13) or kernel weights.

Explicit-step limit with the lagged velocity, per mode of frequency omega damped at rate
``c_d``: ``omega^2 dt^2 + 2 c_d dt < 4`` (:func:`damped_critical_dt`).
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from ._checks import eager

__all__ = ["Stabilization", "STABILIZATIONS", "as_stabilization", "damped_critical_dt"]

# Caughey p = 2 strength, chosen by measurement (benchmarks/README.md, "Stability" and "Stable
# defaults"): the smallest alpha of (0.003, 0.01, 0.03, 0.06, 0.1, ...) that removes every
# growing mode (max Re mu <= 1e-6) is 0.01-0.03 on the 2D scenes, the 3D bar and most user-built
# grids at kernel weights, k = 13 (2D) / 27 (3D), and 0.06 on a symmetry + clamp + traction
# square and on 0.2-jittered 7^3 cubes; the coarsest jittered cubes (6^3) can need 0.1-0.15.
# A larger default would shorten every run's step (the damped critical step is ~0.70 of the
# plain one in 2D and ~0.53 in 3D at 0.06, ~0.38 in 3D at 0.1) and damp resolved waves more
# (the loss grows like alpha).
CAUGHEY_ALPHA = 0.06
DEFAULT_STABILIZATION = "caughey"

STABILIZATIONS = ("none", "rayleigh", "caughey", "hyperviscosity")
# Defaults by measurement (benchmarks/stability.py, README "Stability"): alpha = 0.3 is the
# smallest of (0.1, 0.3, 1) that removed every growing mode of the bar and the annulus at
# k = 13 on structured and 0.2-jittered layouts; hyperviscosity p = 2, alpha = 0.1 was the best
# of (0.1, 1, 10) on the annulus but left growth ~3e-3 on the bar.
DEFAULT_ALPHA = {"none": 0.0, "rayleigh": 0.3, "caughey": CAUGHEY_ALPHA, "hyperviscosity": 0.1}


@dataclasses.dataclass(frozen=True)
class Stabilization:
    """A damping term for :func:`mfpm_jax.simulate` and :func:`mfpm_jax.stability.spectrum`.

    Attributes:
        kind: ``"none"``, ``"rayleigh"``, ``"caughey"`` (simulate's default) or
            ``"hyperviscosity"``.
        alpha: dimensionless strength (None: ``DEFAULT_ALPHA[kind]``). Rayleigh:
            ``beta = alpha h / c``; Caughey: ``beta = alpha (h / c)^(2p - 1)``;
            hyperviscosity: ``gamma = alpha c / h``.
        beta: Rayleigh / Caughey coefficient (time^(2p - 1)); overrides alpha when given.
        p: power: hyperviscosity ``Delta_h^p`` (1 or 2); Caughey ``(-A)^p`` (1, 2 or 3; p = 1
            is Rayleigh damping with ``beta = alpha h / c``). The default 2 applies to both.
    """

    kind: str = "none"
    alpha: float | None = None
    beta: float | None = None
    p: int = 2

    def __post_init__(self):
        if self.kind not in STABILIZATIONS:
            raise ValueError(f"stabilization: kind = {self.kind!r}; use one of {STABILIZATIONS}.")
        allowed = (1, 2, 3) if self.kind == "caughey" else (1, 2)
        if self.p not in allowed:
            raise ValueError(
                f"stabilization: p = {self.p!r}; use one of {allowed} for kind={self.kind!r}."
            )


def as_stabilization(value) -> Stabilization:
    """None / a name / a :class:`Stabilization` -> :class:`Stabilization`."""
    if value is None:
        return Stabilization("none")
    if isinstance(value, str):
        return Stabilization(value)
    if isinstance(value, Stabilization):
        return value
    raise ValueError(
        f"stabilization = {value!r}; use None, one of {STABILIZATIONS} or mf.Stabilization(...)."
    )


def local_lengths(disc) -> np.ndarray:
    """``[N]`` mean distance to the (masked) neighbours, self excluded (host, concrete)."""
    x = np.asarray(disc.problem.cloud.points, float)
    nbr, mask = disc.neighbours, disc.mask.copy()
    mask[:, 0] = False
    d = np.linalg.norm(x[nbr] - x[:, None], axis=-1)
    return np.sum(np.where(mask, d, 0.0), axis=1) / np.maximum(mask.sum(1), 1)


@dataclasses.dataclass(frozen=True)
class Resolved:
    """Host-side numbers of a stabilisation on one discretisation."""

    kind: str
    beta: float  # Rayleigh / Caughey coefficient, in time^(2p - 1)
    gamma: float  # hyperviscosity rate
    p: int  # hyperviscosity or Caughey power (1 for Rayleigh)
    h: np.ndarray  # [N] local lengths

    @property
    def key(self):
        return (self.kind, self.beta, self.gamma, self.p)


def resolve_stabilization(disc, material, stab) -> Resolved:
    """Coefficients from the problem's concrete material and the cloud's spacing."""
    stab = as_stabilization(stab)
    h = local_lengths(disc)
    hm = float(np.mean(h))
    with eager():  # concrete host numbers even when simulate runs under the caller's jit
        c = float(material.wave_speed(disc.dim))
    alpha = stab.alpha
    if alpha is None:
        alpha = DEFAULT_ALPHA["rayleigh" if stab.kind == "caughey" and stab.p == 1 else stab.kind]
    alpha = float(alpha)
    if not (alpha >= 0 and math.isfinite(alpha)):
        raise ValueError(f"stabilization: alpha = {alpha}; use a finite value >= 0.")
    beta = gamma = 0.0
    p = 1 if stab.kind == "rayleigh" else stab.p
    if stab.kind in ("rayleigh", "caughey"):
        beta = float(stab.beta) if stab.beta is not None else alpha * (hm / c) ** (2 * p - 1)
    elif stab.kind == "hyperviscosity":
        gamma = alpha * c / hm
    return Resolved(stab.kind, beta, gamma, p, h)


def caughey_rate(res: Resolved, lam):
    """Damping rate ``c(lambda) = beta (-lambda)^p`` of a Caughey / Rayleigh mode."""
    return res.beta * (-np.asarray(lam, complex)) ** res.p


def laplacian_damping(disc, res: Resolved):
    """``v_full [N, dim] -> [N, dim]``: ``(-1)^(p+1) gamma h^(2p) Delta_h^p v`` (JAX)."""
    ops = disc.ops
    names = ("xx", "yy", "zz")[: disc.dim]
    w = sum(ops.weights[a] for a in names)  # [N, K], 0 on padding
    nbr = jnp.asarray(disc.neighbours)
    scale = jnp.asarray((-1.0) ** (res.p + 1) * res.gamma * res.h ** (2 * res.p))

    def lap(v):
        return jnp.einsum("nk,nkc->nc", w, v[nbr])

    def damp(v):
        out = v
        for _ in range(res.p):
            out = lap(out)
        return scale.astype(v.dtype)[:, None] * out

    return damp


def damped_critical_dt(omega_max: float, damping_max: float) -> float:
    """Largest dt with ``omega^2 dt^2 + 2 c_d dt <= 4`` (leapfrog with lagged damping)."""
    w, c = float(omega_max), float(damping_max)
    if c <= 0:
        return 2.0 / w
    return (-c + math.sqrt(c * c + 4.0 * w * w)) / (w * w)
