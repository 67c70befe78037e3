"""The annulus: a quarter annulus under a sinusoidal body load (2D dynamics, METHOD.md)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .._problem import Displacement, Material, Problem, Symmetry, Traction
from .._stabilize import DEFAULT_STABILIZATION
from . import _exact, _layouts
from ._base import Scene, cloud
from ._report import Scores

__all__ = ["annulus", "ANNULUS_DEFAULTS"]

# Taylor order 4 with the library's order-4 stencils, kernel weights and the default Caughey
# damping: at equal warm time 3-4x more accurate than order 2, structured and 0.2-jittered,
# and stable with the damping on both (benchmarks/README.md, "Annulus at orders 2, 3 and 4").
# At order 2, k = 13 (second order at fixed CFL, better than k = 9 / voronoi; Stability).
ANNULUS_DEFAULTS = {
    "k": {2: 13},
    "weights": "kernel",
    "order": 4,
    "t_end": 1.0,
    "dt": None,
    "save_every": None,
    "stabilization": DEFAULT_STABILIZATION,
}


def annulus(n=4000, layout=None, jitter=0.0, seed=0) -> Scene:
    """Quarter annulus 1 <= r <= 2 under a sinusoidal body load, plane strain (METHOD.md).

    Tags: 1 r=1 (exact displacement), 2 r=2 (exact traction), 3 x=0 and 4 y=0 (symmetry).
    Starts from s = 0 with the exact velocity. ``displacement_l2`` is
    ``||u - u_exact||(t_end) / max_t ||u_exact(t)||`` (the exact field vanishes at t = 1).

    ``n`` is the target particle count; ``layout`` is ``"polar"`` (the default: rings of
    equal spacing) or ``"structured"``; ``jitter`` moves each interior particle by up to that
    fraction of the local spacing, drawn with ``seed`` (``_layouts.annulus_layout``).
    """
    E, nu, rho = 1.0, 0.25, 1.0
    p, tags, nrm = _layouts.annulus_layout(n, layout, jitter, seed)
    unit = lambda x: x / jnp.linalg.norm(x, axis=1, keepdims=True)
    trac = lambda x, t: jnp.einsum(
        "nab,nb->na", _exact.annulus_stress(x, t, E, nu, "strain"), unit(x)
    )
    bcs = {
        1: Displacement(lambda x, t: _exact.annulus_displacement(x, t)),
        2: Traction(trac),
        3: Symmetry(),
        4: Symmetry(),
    }
    body = lambda x, t: _exact.annulus_body_force(x, t, E, nu, rho, "strain")
    problem = Problem(cloud(p, tags, nrm), Material(E=E, nu=nu, rho=rho), bcs, body)
    return Scene(
        "annulus",
        problem,
        lambda x, t=0.0: _exact.annulus_displacement(jnp.asarray(x), t),
        lambda x, t=0.0: _exact.annulus_stress(jnp.asarray(x), t, E, nu, "strain"),
        dict(ANNULUS_DEFAULTS),
        _annulus_errors,
        dynamic=True,
        simulate_kwargs=_annulus_simulate_kwargs,
    )


def _initial_velocity(x):
    return _exact.annulus_velocity(x, 0.0)


def _annulus_simulate_kwargs(disc, keep_frames):
    # every frame's displacement is saved anyway; the run starts from the exact velocity
    return {"v0": _initial_velocity}


def _annulus_errors(disc, traj) -> Scores:
    x = np.asarray(disc.points)
    t = np.asarray(traj.times)
    u = np.asarray(traj.displacement)
    # The exact field is s(x) sin(2 pi t): it vanishes at t = 0 and t = 1, so errors are
    # relative to the largest exact norm over the saved times, not to the norm at that time.
    ex = [np.asarray(_exact.annulus_displacement(jnp.asarray(x), t[i])) for i in range(len(t))]
    ref = max(np.linalg.norm(e) for e in ex)
    errs = [float(np.linalg.norm(u[i] - ex[i]) / ref) for i in range(1, len(t))]
    errors = {"displacement_l2": errs[-1], "displacement_l2_max": max(errs)}
    return Scores(errors, {}, {"t": t[1:], "err": np.array(errs)})
