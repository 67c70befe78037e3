"""The 1D rod: statics against a manufactured solution, and its vibration frequencies."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .._discretize import discretize
from .._dynamics import dense_condensed
from .._problem import Displacement, Material, Problem, Traction
from . import _exact, _layouts
from ._base import Scene, cloud
from ._report import Scores, rel_l2

__all__ = ["rod_1d", "rod_frequencies", "ROD_DEFAULTS"]


ROD_DEFAULTS = {"k": {}, "weights": "voronoi", "order": None}  # no k: the library's 1D k
ROD_DYNAMIC_K = 3  # the stencil of the reported frequencies (see rod_frequencies)


def rod_1d(n=200, layout=None, jitter=0.0, seed=0) -> Scene:
    """1D rod: statics ``u'' = f`` on [0, 1] with u(0) and u'(1) given (E = rho = 1).

    In elasticity form ``E u'' + b = 0`` with ``b = -f``; the traction at x = 1 is ``u'(1)``.
    The report also gives the first 5 angular frequencies of the fixed-free rod on the same
    particles (``frequency_error``, max relative error against ``(2j - 1) pi / 2``), with the
    rod's stable dynamic stencil ``ROD_DYNAMIC_K`` whatever k the statics use.

    ``n`` is the particle count; ``layout`` is ``"uniform"`` (the default) or
    ``"chebyshev"``; ``jitter`` and ``seed`` move the particles as in the other scenes
    (``_layouts.rod_layout``).
    """
    p, tags, nrm = _layouts.rod_layout(n, layout, jitter, seed)
    u0 = lambda x, t: _exact.rod_displacement(x)
    tr = lambda x, t: _exact.rod_strain(x)
    body = lambda x, t: -_exact.rod_rhs(x)
    bcs = {1: Displacement(u0), 2: Traction(tr)}
    problem = Problem(cloud(p, tags, nrm), Material(E=1.0, nu=0.0, rho=1.0), bcs, body)
    exact_u = lambda x, t=0.0: _exact.rod_displacement(jnp.asarray(x))
    exact_s = lambda x, t=0.0: _exact.rod_strain(jnp.asarray(x))[..., None]
    return Scene("rod_1d", problem, exact_u, exact_s, dict(ROD_DEFAULTS), _rod_errors)


def _rod_errors(disc, sol) -> Scores:
    x = np.asarray(disc.points)
    omega, ferr = _frequencies(disc.problem.cloud, ROD_DYNAMIC_K, 5)
    errors = {
        "displacement_l2": rel_l2(sol.displacement, _exact.rod_displacement(x)),
        "frequency_error": ferr,
    }
    return Scores(errors, {"frequencies": [float(w) for w in omega]})


def rod_frequencies(n=200, layout=None, jitter=0.0, seed=0, k=None, n_modes=5):
    """Angular frequencies of the fixed-free rod (E = rho = 1) from the condensed operator.

    Returns ``(omega [n_modes], max relative error against (2j - 1) pi / 2)``. ``k=None``
    takes ``ROD_DYNAMIC_K`` = 3 (the two nearest neighbours): its spectrum has no growing
    mode, on uniform and 0.2-jittered rods, and the first 5 frequencies converge at second
    order. The 1D statics default k = 5 has complex eigenvalues at the top of the spectrum
    that no damping of ``alpha <= 1`` removes (benchmarks/README.md, "Stability").
    """
    p, tags, nrm = _layouts.rod_layout(n, layout, jitter, seed)
    return _frequencies(cloud(p, tags, nrm), ROD_DYNAMIC_K if k is None else k, n_modes)


def _frequencies(rod_cloud, k, n_modes):
    prob = Problem(
        rod_cloud,
        Material(E=1.0, nu=0.0, rho=1.0),
        {1: Displacement(0.0), 2: Traction(0.0)},
    )
    A = dense_condensed(discretize(prob, k=k))
    lam = np.linalg.eigvals(A)
    omega = np.sort(np.sqrt(np.abs(lam)))[:n_modes]
    exact = np.asarray(_exact.rod_frequencies(n_modes))
    return omega, float(np.max(np.abs(omega - exact) / exact))
