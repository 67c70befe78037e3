"""The 1D rod: statics against a manufactured solution, and its vibration frequencies."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .._discretize import discretize
from .._dynamics import dense_condensed
from .._problem import Displacement, Material, Problem, Traction
from . import _exact, _layouts
from ._base import Scene, cloud
from ._report import rel_l2

__all__ = ["rod_1d", "rod_frequencies", "ROD_DEFAULTS"]


ROD_DEFAULTS = {"k": {}, "weights": "voronoi", "order": None}  # no k: the library's 1D k


def rod_1d(n=200, layout=None, jitter=0.0, seed=0) -> Scene:
    """1D rod: statics ``u'' = f`` on [0, 1] with u(0) and u'(1) given (E = rho = 1).

    In elasticity form ``E u'' + b = 0`` with ``b = -f``; the traction at x = 1 is ``u'(1)``.
    The report also gives the first 5 angular frequencies of the fixed-free rod on the same
    layout (``frequency_error``, max relative error against ``(2n - 1) pi / 2``).
    """
    p, tags, nrm = _layouts.rod_layout(n, layout, jitter, seed)
    u0 = lambda x, t: _exact.rod_displacement(x)
    tr = lambda x, t: _exact.rod_strain(x)
    body = lambda x, t: -_exact.rod_rhs(x)
    bcs = {1: Displacement(u0), 2: Traction(tr)}
    problem = Problem(cloud(p, tags, nrm), Material(E=1.0, nu=0.0, rho=1.0), bcs, body)
    return Scene(
        "rod_1d",
        problem,
        lambda x, t=0.0: _exact.rod_displacement(jnp.asarray(x)),
        lambda x, t=0.0: _exact.rod_strain(jnp.asarray(x))[..., None],
        dict(ROD_DEFAULTS),
        _rod_report,
    )


def _rod_report(scene, disc, sol, opts):
    x = np.asarray(disc.points)
    omega, ferr = rod_frequencies(disc.n, k=opts.get("k"))
    return {
        "displacement_l2": rel_l2(sol.displacement, scene.exact_displacement(x)),
        "frequency_error": ferr,
    }, {"frequencies": [float(w) for w in omega]}


def rod_frequencies(n=200, layout=None, jitter=0.0, seed=0, k=None, n_modes=5):
    """Angular frequencies of the fixed-free rod (E = rho = 1) from the condensed operator.

    ``k=None`` takes 3 (the two nearest neighbours): its spectrum has no growing mode, on
    uniform and 0.2-jittered rods, and the first 5 frequencies converge at order 1.9-2.0 with
    errors 4x below k = 5. The 1D statics default k = 5 has complex eigenvalues at the top of
    the spectrum (growth 4.8 per unit time at n = 50, 19 at n = 200) that no damping of
    ``alpha <= 1`` removes (benchmarks/README.md, "Stability").
    """
    k = 3 if k is None else k
    p, tags, nrm = _layouts.rod_layout(n, layout, jitter, seed)
    prob = Problem(
        cloud(p, tags, nrm),
        Material(E=1.0, nu=0.0, rho=1.0),
        {1: Displacement(0.0), 2: Traction(0.0)},
    )
    A = dense_condensed(discretize(prob, k=k))
    lam = np.linalg.eigvals(A)
    omega = np.sort(np.sqrt(np.abs(lam)))[:n_modes]
    exact = np.asarray(_exact.rod_frequencies(n_modes))
    return omega, float(np.max(np.abs(omega - exact) / exact))
